"""Copy a run's policy and its records into a small folder that ``agents.load`` reads.

    python -m ballbeam_train.export runs/ppo-0 pretrained/ppo          # the best validation model
    python -m ballbeam_train.export runs/ppo-0 pretrained/ppo --final  # the final model

The folder gets ``model.zip``, ``normalization.json``, ``run.json`` (with ``exported`` telling
which model and from where), ``config.yaml``, ``evaluations.csv`` and ``score.json``; no
checkpoints, replay buffers or TensorBoard logs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from agents.learned import MODEL_FILE, NORM_FILE, RUN_FILE

__all__ = ["export_run", "main"]


def export_run(run: str | Path, dest: str | Path, final: bool = False, force: bool = False) -> Path:
    """Copy the best (or final) model of ``run`` with its records into ``dest``; returns ``dest``."""
    run, dest = Path(run), Path(dest)
    meta_path = run / RUN_FILE
    if not meta_path.is_file():
        raise FileNotFoundError(f"{run} is not a train.py run folder (no {RUN_FILE})")
    src = run if final else run / "best"
    if not (src / MODEL_FILE).is_file():
        raise FileNotFoundError(f"{src / MODEL_FILE} does not exist")
    if dest.exists() and any(dest.iterdir()) and not force:
        raise FileExistsError(f"{dest} is not empty; pass --force to replace its files")
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy2(src / MODEL_FILE, dest / MODEL_FILE)
    if (src / NORM_FILE).is_file():
        shutil.copy2(src / NORM_FILE, dest / NORM_FILE)
    for name in ("config.yaml", "evaluations.csv"):
        if (run / name).is_file():
            shutil.copy2(run / name, dest / name)
    meta = json.loads(meta_path.read_text())
    score = (
        json.loads((src / "score.json").read_text()) if (src / "score.json").is_file() else meta.get("best")
    )
    if score is not None:
        (dest / "score.json").write_text(json.dumps(score, indent=2) + "\n")
    meta["exported"] = {"model": "final" if final else "best", "from": run.name, "validation": score}
    (dest / RUN_FILE).write_text(json.dumps(meta, indent=2, default=float) + "\n")
    return dest


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ballbeam_train.export", description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="train.py run folder")
    p.add_argument("dest", type=Path, help="folder to write")
    p.add_argument("--final", action="store_true", help="the final model instead of the best one")
    p.add_argument("--force", action="store_true", help="replace the files of a non-empty folder")
    args = p.parse_args(argv)
    try:
        out = export_run(args.run, args.dest, args.final, args.force)
    except (FileNotFoundError, FileExistsError) as exc:
        print(f"export: error: {exc}", file=sys.stderr)
        return 2
    print(f"exported {args.run} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
