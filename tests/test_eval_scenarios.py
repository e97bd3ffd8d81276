"""Scenario files and leaderboard aggregation (ballbeam_eval.scenarios, ballbeam_eval.leaderboard)."""

from __future__ import annotations

import math
import re

import gymnasium as gym
import pytest

import ballbeam_env  # noqa: F401
from ballbeam_eval.leaderboard import aggregate, cell_text, format_table, pivot_markdown
from ballbeam_eval.scenarios import (
    MAX_SEEDS,
    ScenarioError,
    available_scenarios,
    parse_scenario,
    parse_seeds,
    resolve_scenarios,
)

COURSE = ["sine", "square", "tester", "eval_random", "safety"]


def test_shipped_scenarios_and_groups():
    assert set(available_scenarios()) >= set(COURSE) | {f"{n}_hw" for n in COURSE}
    assert [s.name for s in resolve_scenarios(None)] == COURSE
    assert [s.name for s in resolve_scenarios(["hardware"])] == [f"{n}_hw" for n in COURSE]
    by_name = {s.name: s for s in resolve_scenarios(["all"])}
    assert len(by_name) >= 10
    assert by_name["tester"].env["x0"] == [-0.19, 0.0, 0.0, 0.0]
    assert by_name["sine"].env["x0"][2] == pytest.approx(math.radians(-55))
    assert len(by_name["eval_random"].seeds) >= 3 and min(by_name["eval_random"].seeds) >= 1000
    assert by_name["safety"].env["reference"] == {"kind": "constant", "level": 0.19}
    for name in COURSE:
        course, hw = by_name[name], by_name[f"{name}_hw"]
        assert (
            course.duration == 90
            and course.env.get("plant", "ideal") == "ideal"
            and "hardware" not in course.env
        )
        assert hw.duration == 90 and hw.env["plant"] == "friction"  # the rig runs of Table V
        assert hw.env["hardware"]["z_std"] > 0 and hw.env["hardware"]["encoder_counts"] == 4096
        # the same start but the ball released 5 cm uphill as on the rig (report, V-3), but the tester's
        assert hw.env["reference"] == course.env["reference"] and hw.env["x0"][1:] == course.env["x0"][1:]
        env = gym.make("BallBeam-v0", **hw.env_kwargs(duration=1.0))
        cfg = env.unwrapped.config
        assert cfg.plant == "friction" and cfg.hardware.active and cfg.n_steps == 100
        env.close()


def test_scenario_keys_duplicates_and_paths(tmp_path):
    s = parse_scenario(
        "reference: {kind: sine, amplitude: 0.1}\nx0: [0, 0, 10 deg, 0]\nseeds: '0-2'\n", "mine"
    )
    assert s.seeds == (0, 1, 2) and s.env["x0"][2] == pytest.approx(math.radians(10)) and s.duration == 90
    assert (
        s.config_hash
        == parse_scenario("reference: {kind: sine, amplitude: 0.1}\nx0: [0, 0, 10 deg, 0]\n", "x").config_hash
    )
    path = tmp_path / "mine.yaml"
    path.write_text("reference: tester\nduration: 9\n")
    got = resolve_scenarios([str(path), "sine", "sine"])
    assert [g.name for g in got] == ["mine", "sine"] and got[0].duration == 9
    with pytest.raises(ScenarioError, match="does not exist"):
        resolve_scenarios([str(tmp_path / "nope.yaml")])
    with pytest.raises(ScenarioError, match="bad.yaml:1: a scenario must be a mapping"):
        parse_scenario("- 1\n- 2\n", "bad", "bad.yaml")


def test_yaml_1_2_exponents_are_numbers_in_a_scenario():
    """``dt: 1e-2`` is 0.01 (PyYAML alone reads a string and the scenario was refused)."""
    text = "reference: sine\nduration: {d}\ndt: {dt}\nplant_params: {{K: {k}}}\n"
    plain = parse_scenario(text.format(d="2.0", dt="0.01", k="1.5"), "x")
    written = parse_scenario(text.format(d="2e0", dt="1e-2", k="15e-1"), "x")
    assert written.env["dt"] == 0.01 and written.duration == 2.0
    assert written.config_hash == plain.config_hash


def test_parse_seeds():
    assert parse_seeds("0,2,5-7") == (0, 2, 5, 6, 7)
    assert parse_seeds([3, 3, 1]) == (3, 1)
    assert parse_seeds(4) == (4,)
    for bad in ("", "a", "5-2", [-1], [True], []):
        with pytest.raises(ValueError):
            parse_seeds(bad)


def test_huge_seed_ranges_are_refused_before_any_list_is_built():
    with pytest.raises(ValueError, match=f"more than {MAX_SEEDS} seeds"):
        parse_seeds("0-4294967295")  # would be a 4e9-element list
    with pytest.raises(ValueError, match=f"more than {MAX_SEEDS} seeds"):
        parse_seeds(f"0-{MAX_SEEDS // 2},{MAX_SEEDS}-{2 * MAX_SEEDS}")  # the count adds up over parts
    with pytest.raises(ValueError, match=r"\[0, 2\*\*32\)"):
        parse_seeds("4294967290-4294967296")
    many = parse_seeds(f"0-{MAX_SEEDS - 1}")  # the most allowed; duplicates dropped in one pass
    assert len(many) == MAX_SEEDS and many[:3] == (0, 1, 2)
    assert parse_seeds([5, 3, 5, 1, 3]) == (5, 3, 1)


def test_huge_seed_ranges_are_a_usage_error(tmp_path, capsys):
    from ballbeam_eval import cli

    code = cli.main(["--db", str(tmp_path / "lb.sqlite"), "--agents", "lqr", "--seeds", "0-4294967295"])
    err = capsys.readouterr().err
    assert code == 2 and "more than" in err and not (tmp_path / "lb.sqlite").exists()


@pytest.mark.parametrize(
    "raw, message",
    [
        (b"reference: sine\ndescription: caf\xe9\n", "bad.yaml is not UTF-8 text (byte 0xe9 at position 32)"),
        (
            b"reference: sine\nduration: 5\nduration: 9\n",
            "duplicate key 'duration' (line 3; first on line 2)",
        ),
        (b"reference: {kind: sine, amplitude: 0.1, amplitude: 0.2}\n", "duplicate key 'amplitude'"),
        (b"reference: sine\nlimits: {u_max: 3}\nlimits: {u_max: 4}\n", "duplicate key 'limits' (line 3"),
    ],
)
def test_non_utf8_and_duplicate_keys_are_rejected(tmp_path, capsys, raw, message):
    path = tmp_path / "bad.yaml"
    path.write_bytes(raw)
    with pytest.raises(ScenarioError, match=re.escape(message)):
        resolve_scenarios([str(path)])
    from ballbeam_eval import cli

    code = cli.main(["--db", str(tmp_path / "lb.sqlite"), "--agents", "lqr", "--scenarios", str(path)])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err


def test_bad_rig_options_are_a_usage_error_before_any_run(tmp_path, capsys):
    from ballbeam_eval import cli

    for spec, message in (
        ("emulator,u_maxx=3", "u_maxx"),
        ("emulator,u_max=abc", "u_max"),
        ("emulator,emulator.speed=2", "unknown key(s) ['speed'] in emulator options"),
        ("serial:/dev/null,emulator.latency=0.01", "only for --rig emulator"),
        ("serial:/dev/null,baudrate=-5", "baudrate"),
    ):
        code = cli.main(["--db", str(tmp_path / "lb.sqlite"), "--no-progress", "--backend", "rig", "--rig", spec,
                         "--agents", "pid_lqr_hw", "--scenarios", "sine_hw"])  # fmt: skip
        err = capsys.readouterr().err
        assert code == 2 and message in err and "Traceback" not in err, (spec, err)
    assert not (tmp_path / "lb.sqlite").exists() or not cli_rows(tmp_path / "lb.sqlite")


def cli_rows(db):
    from ballbeam_eval.store import Store

    with Store(db, create=False) as s:
        return s.runs()


def row(i, agent, scenario, seed, total, status="completed", hash_="a1", duration=90.0, created="2026-01-01"):
    return {
        "id": i, "agent": agent, "agent_hash": hash_, "safety_filter": 1, "backend": "sim", "scenario": scenario,
        "scenario_hash": "s1", "scenario_config": {"order": {"sine": 10, "eval_random": 40}[scenario],
                                                   "env": {"duration": 90.0}},
        "duration": duration, "seed": seed, "status": status, "total": total,
        "tracking": total if math.isfinite(total) else 1.0, "energy": 0.0, "safety": 0.0, "created": created,
    }  # fmt: skip


def test_aggregation_mean_spread_failures_and_best_config():
    rows = [
        row(1, "a", "eval_random", 0, 1.0),
        row(2, "a", "eval_random", 1, 3.0),
        row(3, "a", "eval_random", 1, 2.0),  # re-run of seed 1 replaces the first
        row(4, "a", "sine", 0, 0.5),
        row(5, "a", "sine", 0, 0.4, hash_="a2"),  # another config of "a": the best one is shown
        row(6, "b", "sine", 0, math.inf, status="failed"),
        row(7, "b", "eval_random", 0, 2.0),
        row(8, "b", "eval_random", 1, math.inf, status="failed"),
        row(9, "a", "sine", 0, 9.0, duration=2.0),  # a shorter horizon is its own column
        row(10, "a", "eval_random", 0, 0.1, hash_="a3"),  # one lucky seed of another config
    ]
    entries = {(e.label, e.column): e for e in aggregate(rows)}
    e = entries[("a", "eval_random")]
    assert (e.n, e.total_mean, e.total_std, e.run_ids) == (2, 1.5, 0.5, [1, 3])
    assert cell_text(e) == "1.500 ± 0.500"
    assert entries[("a", "sine")].total_mean == 0.4 and entries[("a", "sine")].agent_hash == "a2"
    assert cell_text(entries[("b", "sine")]) == "failed"
    assert cell_text(entries[("b", "eval_random")]) == "inf (1/2 failed)"
    assert entries[("a", "sine [2 s]")].total_mean == 9.0
    table = pivot_markdown(list(entries.values()))
    lines = table.splitlines()
    assert lines[0] == "| agent | sine | sine [2 s] | eval_random |"
    assert lines[2].startswith("| a |") and lines[3].startswith("| b |")  # fewer failures first
    assert "inf" in format_table(list(entries.values()), "csv")
    assert '"total_mean": null' in format_table(list(entries.values()), "json")


def test_a_changed_scenario_gets_its_own_column():
    rows = [row(1, "a", "sine", 0, 0.5), {**row(2, "a", "sine", 0, 0.1), "scenario_hash": "s2"}]
    columns = sorted(e.column for e in aggregate(rows))
    assert columns == ["sine #s1", "sine #s2"]


def test_scenario_groups_are_the_tags_in_order():
    from ballbeam_eval.scenarios import scenario_groups

    groups = scenario_groups()
    assert list(groups)[:3] == ["course", "hardware", "robust"] and list(groups)[-1] == "all"
    for group, names in groups.items():
        assert [s.name for s in resolve_scenarios([group])] == names
    assert sorted(groups["all"]) == available_scenarios()
