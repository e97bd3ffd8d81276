"""Copy a run's policy and its records into a small folder that ``agents.load`` reads.

    python -m ballbeam_train.export runs/ppo-0 pretrained/ppo          # the best validation model
    python -m ballbeam_train.export runs/ppo-0 pretrained/ppo --final  # the final model
    python -m ballbeam_train.export old-run new-folder --trust-model   # convert an SB3 model.zip

The folder gets ``model.json`` + ``model.pt`` (the safe format of :mod:`agents.model_file`),
``normalization.json``, ``run.json`` (with ``exported`` telling which model and from where),
``config.yaml``, ``evaluations.csv`` and ``score.json``; no checkpoints, replay buffers or
TensorBoard logs. A run saved before the safe format has a stable-baselines3 ``model.zip``;
``--trust-model`` loads it (SB3 unpickles it: only for runs you made or trust) and writes it in
the safe format, after which nothing needs to be trusted again.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from agents.learned import MODEL_FILE, NORM_FILE, RUN_FILE, load_sb3_zip, zip_algo
from agents.model_file import MODEL_JSON, MODEL_PT, UNSAFE_ZIP, save_model
from agents.run_record import ModelFileError, read_json
from ballbeam_train import jsonio

__all__ = ["export_run", "main"]


def _copy_model(src: Path, dest: Path, trust: bool) -> None:
    if (src / MODEL_JSON).is_file():
        for name in (MODEL_JSON, MODEL_PT):
            shutil.copy2(src / name, dest / name)
        return
    zip_path = src / MODEL_FILE
    if not trust:
        raise ModelFileError(UNSAFE_ZIP.format(path=zip_path))
    algo = zip_algo(zip_path)
    if algo is None:
        raise ModelFileError(f"{zip_path}: cannot tell which algorithm wrote it")
    save_model(load_sb3_zip(zip_path, algo, "cpu"), dest)


def export_run(
    run: str | Path, dest: str | Path, final: bool = False, force: bool = False, trust: bool = False
) -> Path:
    """Copy the best (or final) model of ``run`` with its records into ``dest``; returns ``dest``."""
    run, dest = Path(run), Path(dest)
    meta_path = run / RUN_FILE
    if not meta_path.is_file():
        raise FileNotFoundError(f"{run} is not a train.py run folder (no {RUN_FILE})")
    src = run if final else run / "best"
    if not final and not src.is_dir():
        raise FileNotFoundError(
            f"{run} has no best/ folder (no validation saved a best model); use --final to export "
            "the final model"
        )
    if not ((src / MODEL_JSON).is_file() or (src / MODEL_FILE).is_file()):
        raise FileNotFoundError(f"{src} holds no model ({MODEL_JSON} or {MODEL_FILE})")
    if dest.exists() and any(dest.iterdir()) and not force:
        raise FileExistsError(f"{dest} is not empty; pass --force to replace its files")
    dest.mkdir(parents=True, exist_ok=True)
    _copy_model(src, dest, trust)
    if (dest / MODEL_FILE).is_file():
        (dest / MODEL_FILE).unlink()  # the pickled zip, converted (or left by an older export)
    if (src / NORM_FILE).is_file() and (src / NORM_FILE).resolve() != (dest / NORM_FILE).resolve():
        shutil.copy2(src / NORM_FILE, dest / NORM_FILE)
    for name in ("config.yaml", "evaluations.csv"):
        if (run / name).is_file() and (run / name).resolve() != (dest / name).resolve():
            shutil.copy2(run / name, dest / name)
    meta = read_json(meta_path, "run record")
    score = read_json(src / "score.json", "score") if (src / "score.json").is_file() else meta.get("best")
    if score is not None:
        (dest / "score.json").write_text(jsonio.dumps(score, indent=2) + "\n")
    if "exported" not in meta or run.resolve() != dest.resolve():
        meta["exported"] = {"model": "final" if final else "best", "from": run.name, "validation": score}
    (dest / RUN_FILE).write_text(jsonio.dumps(meta, indent=2) + "\n")
    return dest


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ballbeam_train.export", description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="train.py run folder")
    p.add_argument("dest", type=Path, help="folder to write")
    p.add_argument("--final", action="store_true", help="the final model instead of the best one")
    p.add_argument("--force", action="store_true", help="replace the files of a non-empty folder")
    p.add_argument(
        "--trust-model",
        action="store_true",
        help="convert a stable-baselines3 model.zip (SB3 unpickles it: only for runs you made or trust)",
    )
    args = p.parse_args(argv)
    try:
        out = export_run(args.run, args.dest, args.final, args.force, args.trust_model)
    except (FileNotFoundError, FileExistsError, ModelFileError) as exc:
        print(f"export: error: {exc}", file=sys.stderr)
        return 2
    print(f"exported {args.run} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
