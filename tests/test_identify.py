"""Identification of hardware-like plants: rig logs to costs, a tiny fit that recovers a known
plant, the calibration command's scenario file, and the checks of the fitted parameters."""

import csv
import json
import math

import gymnasium as gym
import pytest

import agents
import ballbeam_env  # noqa: F401
from ballbeam_env.params import ConfigError
from ballbeam_eval import identify
from ballbeam_eval.scenarios import load_scenario

# The rig backend's documented run-log columns (docs/rig_setup.md, "Logs").
COLUMNS = ("phase", "k", "t", "lateness", "round_trip", "z", "theta", "u_cmd", "u_sent", "miss")


def _simulated_log(path, model, agent="pid_lqr_hw", scenario="sine_hw", duration=6.0, seed=0):
    """Run ``agent`` on ``scenario`` with ``model`` as the plant and write the run as a rig log
    (with the true z, which the env scores, for z); return the env's own score of the run."""
    sc = identify._scenario(scenario)
    kw = identify.apply_model(sc.env_kwargs(duration), model)
    env = gym.make("BallBeam-v0", **kw)
    ag = agents.make(agent, context=agents.AgentContext.from_env_config(env.unwrapped.config))
    obs, info = env.reset(seed=seed)
    rows, k = [], 0
    while True:
        action, _ = ag.predict(obs)
        obs, _, term, trunc, nxt = env.step(action)
        z, th = info["state"][0], info["state"][2]
        rows.append(("run", k, info["time"] + 1e-4, 1e-4, 2e-4, z, th, nxt["voltage"], nxt["voltage"], 0))
        info, k = nxt, k + 1
        if term or trunc:
            break
    rows.append(("run", k, info["time"] + 1e-4, 1e-4, 2e-4, info["state"][0], info["state"][2], 0.0, 0.0, 0))
    with open(path, "w", newline="") as f:
        f.write("# ballbeam rig run " + json.dumps({"dt": 0.01, "x0": list(kw["x0"])}) + "\n")
        w = csv.writer(f)
        w.writerow(COLUMNS)
        w.writerow(("reset", 0, 0.0, 0, 0, 0.0, 0.0, 1.0, 1.0, 0))  # a start-pose row: skipped
        for r in rows:
            w.writerow([f"{v:.6f}" if isinstance(v, float) else v for v in r])
        f.write("# stop reason=completed\n")
    return info["episode_cost"]


def test_log_costs_are_the_env_score(tmp_path):
    model = identify.HardwareModel(u_deadzone=0.3, z_std=0.0005)
    log = tmp_path / "run.csv"
    cost = _simulated_log(log, model, duration=3.0)
    (run,) = identify.targets_from_logs([("pid_lqr_hw", "sine_hw", log)])
    assert run.tracking == pytest.approx(cost["tracking"], rel=1e-3)
    assert run.energy == pytest.approx(cost["energy"], rel=1e-3)
    assert run.scenario.env["duration"] == pytest.approx(3.0)
    assert run.scenario.env["x0"][0] == pytest.approx(0.05)


def test_tiny_fit_recovers_a_known_deadzone(tmp_path):
    """Logs made with a 0.45 V deadzone (other parameters at their defaults); fitting the
    deadzone alone to them finds it."""
    true = identify.HardwareModel(u_deadzone=0.45)
    entries = []
    for agent, scenario in (("pid_lqr_hw", "sine_hw"), ("fl_hw", "square_hw")):
        log = tmp_path / f"{agent}_{scenario}.csv"
        _simulated_log(log, true, agent, scenario, duration=4.0)
        entries.append((agent, scenario, log))
    runs = identify.targets_from_logs(entries)
    model, cost = identify.fit(runs, free=["u_deadzone"], trials=14, seed=0, log=tmp_path / "trials.jsonl")
    assert model.u_deadzone == pytest.approx(0.45, abs=0.08)
    assert len((tmp_path / "trials.jsonl").read_text().splitlines()) == 14
    # the nominal deadzone (the prior mean, tried first) fits worse
    nominal = identify.HardwareModel(u_deadzone=identify.SPACE["u_deadzone"].prior)
    sim = identify.simulate(nominal, runs)
    assert sum(identify.residuals(nominal, sim, runs, free=["u_deadzone"]) ** 2) > cost


def test_calibrate_command_writes_a_loadable_scenario(tmp_path, capsys):
    log = tmp_path / "a.csv"
    _simulated_log(log, identify.HardwareModel(u_deadzone=0.2), duration=2.0)
    out = tmp_path / "fit"
    code = identify.main(["calibrate", "--run", "pid_lqr_hw", "sine_hw", str(log), "--trials", "2",
                          "--free", "u_deadzone", "mu_s", "--out", str(out), "--name", "lab1"])  # fmt: skip
    assert code == 0
    sc = load_scenario(out / "lab1_sine_hw.yaml")
    fitted = json.loads((out / "model.json").read_text())["model"]
    assert sc.env["plant_params"]["u_deadzone"] == pytest.approx(fitted["u_deadzone"])
    assert sc.env["plant"] == "friction" and sc.env["reference"]["kind"] == "sine"
    assert "| pid_lqr_hw, sine_hw |" in capsys.readouterr().out


def test_bad_inputs_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match=r"model\.mu_s .*allowed \[0\.0, 0\.4\]"):
        identify.HardwareModel(mu_s=0.9)
    with pytest.raises(ConfigError, match="model.delay must be an integer"):
        identify.HardwareModel(delay=1.5)
    with pytest.raises(ConfigError, match="unknown fitted parameter"):
        identify.fit([], free=["gravity"], trials=1)
    bad = tmp_path / "bad.csv"
    bad.write_text("phase,k,t\nrun,0,zero\n")
    with pytest.raises(ConfigError, match="not a rig run log row"):
        identify.targets_from_logs([("pid_lqr_hw", "sine_hw", bad)])
    assert identify.main(["fit-report", "--hold-out", "pid_lqr_hw:sine_hw:total", "--trials", "1"]) == 2


def test_shipped_hw_scenarios_carry_one_fitted_plant():
    """Every hardware-like scenario has the same plant, inside the fit's ranges."""
    plants = set()
    for name in ("sine_hw", "square_hw", "eval_random_hw", "tester_hw", "safety_hw"):
        env = load_scenario(identify.scenario_dir() / f"{name}.yaml", name).env
        hw, pp, rnd = env["hardware"], env["plant_params"], env.get("randomize", {})
        model = identify.HardwareModel(
            mu_s=pp["mu_s"], mu_r=pp["mu_r"], u_deadzone=pp.get("u_deadzone", 0.0),
            K_scale=rnd.get("K_scale", 1.0), tau_scale=rnd.get("tau_scale", 1.0), z_std=hw["z_std"],
            delay=hw["input_delay_steps"],
        )  # fmt: skip
        assert hw["z_std_servo_end"] == pytest.approx(hw["z_std"] * (math.sqrt(5) - 1), rel=0.01)
        plants.add(model)
    assert len(plants) == 1


@pytest.mark.slow
def test_calibrate_on_the_rig_emulator(tmp_path, monkeypatch):
    """The whole calibration on the rig emulator: four short rig runs through the evaluate
    command, their logs paired and fitted, a station scenario written."""
    monkeypatch.chdir(tmp_path)
    code = identify.main(["calibrate", "--rig", "emulator", "--duration", "2", "--trials", "2",
                          "--free", "u_deadzone", "--out", "fit", "--name", "emu"])  # fmt: skip
    assert code == 0
    assert load_scenario(tmp_path / "fit" / "emu_square_hw.yaml").env["plant"] == "friction"
    assert len(list((tmp_path / "runs" / "rig").glob("*.csv"))) == 4
