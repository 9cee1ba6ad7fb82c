"""Training curves of the shipped models, for the report's curve cells.

A codec's manifest carries its own curve (``history``: the evaluation PSNR every
``eval_every`` rounds). The formation policies' curves live in their training runs
(``runs/<stage>/<policy>_s<seed>/history.json``), which are not shipped; ``collect`` reduces
the runs of the shipped pair's fine-tunes to ``models/training_curves.json`` (a few kB), so
a clean clone draws the same figure. Rebuild it after retraining::

    python -m experiments.curves collect            # runs/{route,frame,dense,separation}

Each curve is a list of series ``{"label", "x", "y"}``; ``metric`` names what ``y`` is:

- codec: a receiver at an SNR (``awgn@10``), x = training round (a fine-tune's rounds count
  on from the last round of the codec it started from);
- detector: ``obj_loss`` or ``box_loss``, the training losses per epoch (its manifest's
  ``train_history``), x = epoch;
- policy: ``validation_success`` (mean success over the run's validation scenes, every
  ``eval_every`` iterations) or ``train_success`` (the training episodes' success, a
  running mean over 5 iterations), x = iteration of the stage; one series per stage and seed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

__all__ = ["CURVES_FILE", "POLICY_STAGES", "collect", "curve_series", "curve_sources"]

CURVES_FILE = "models/training_curves.json"
POLICY_STAGES = ("route", "frame", "dense", "separation")
"""The shipped pair's fine-tunes in the order ``autonomy/configs/train_all.sh`` runs them (its
first step, ``train_shipped.sh``, kept no run history)."""
_SMOOTH = 5


def _manifest(model: str) -> Path:
    from autonomy.flight.config import resolve_model_path
    return Path(resolve_model_path(str(Path(model).with_suffix(".manifest.json"))))


def curve_sources(model: str) -> list[str]:
    """The files a model's curve is read from (their sha256 enter the cell's cache key)."""
    man = json.loads(_manifest(model).read_text())
    if "train_history" in man:
        return [str(Path(model).with_suffix(".manifest.json"))]
    if "history" in man:
        start = man.get("config", {}).get("train", {}).get("init_from") or ""
        return [str(Path(m).with_suffix(".manifest.json")) for m in [model] + ([start] if start else [])]
    return [CURVES_FILE]


def curve_series(model: str, metric: str) -> list[dict]:
    """``model``'s training curve of ``metric``: a list of ``{"label", "x", "y"}``."""
    man = json.loads(_manifest(model).read_text())
    if "history" in man:
        hist = man["history"]
        known = sorted({k for h in hist for k in h["psnr_db"]})
        if metric not in known:
            raise ValueError(f"{model}: its history has no {metric!r}; it has {known}")
        # a fine-tune continues its start's curve: its rounds count on from the start's last one
        start = man.get("config", {}).get("train", {}).get("init_from") or ""
        offset, label = 0, Path(model).stem
        if start and _manifest(start).exists():
            offset = max((h["round"] for h in json.loads(_manifest(start).read_text()).get("history", [])), default=0)
            label += f" (from {Path(start).stem})"
        return [{"label": label, "x": [offset + h["round"] for h in hist], "y": [h["psnr_db"][metric] for h in hist]}]
    if "train_history" in man:  # the detector: its training losses per epoch
        hist = man["train_history"]
        known = sorted(k for k in hist[0] if k not in ("epoch", "wall_s")) if hist else []
        if metric not in known:
            raise ValueError(f"{model}: its train_history has no {metric!r}; it has {known}")
        return [{"label": Path(model).stem, "x": [h["epoch"] for h in hist], "y": [h[metric] for h in hist]}]
    from autonomy.flight.config import resolve_model_path
    path = Path(resolve_model_path(CURVES_FILE))
    if not path.exists():
        raise FileNotFoundError(f"{CURVES_FILE} is missing: build it with `python -m experiments.curves collect`")
    curves = json.loads(path.read_text())
    name = Path(model).stem
    if name not in curves["models"]:
        raise ValueError(f"{CURVES_FILE} has no curves of {name!r}; it has {sorted(curves['models'])}")
    runs = curves["models"][name]["runs"]
    metrics = sorted({k for r in runs for k in r["curves"]})
    if metric not in metrics:
        raise ValueError(f"{name}: no curve {metric!r}; there are {metrics}")
    return [{"label": f"{r['stage']} s{r['seed']}" + (" (kept)" if r["kept"] else ""),
             "x": r["curves"][metric]["x"], "y": r["curves"][metric]["y"]} for r in runs if metric in r["curves"]]


def _run_curves(history: list[dict]) -> dict:
    def success(v):  # older runs logged the rate, newer ones the whole evaluation
        return v["success_rate"] if isinstance(v, dict) else v

    evals = [(h["iteration"], [success(v) for k, v in h.items() if k.startswith("eval_")]) for h in history]
    evals = [(i, v) for i, v in evals if v]
    train = [(h["iteration"], h["train_success"]) for h in history if "train_success" in h]
    out = {}
    if evals:
        out["validation_success"] = {"x": [i for i, _ in evals],
                                     "y": [round(float(np.mean(v)), 4) for _, v in evals]}
    if train:
        y = np.array([s for _, s in train], dtype=float)
        smooth = [float(np.mean(y[max(0, k - _SMOOTH + 1):k + 1])) for k in range(len(y))]
        out["train_success"] = {"x": [i for i, _ in train], "y": [round(s, 4) for s in smooth]}
    return out


def collect(runs_root: Path = Path("runs"), stages: tuple[str, ...] = POLICY_STAGES) -> dict:
    """The curves of the policy runs under ``runs_root/<stage>/``, with which seed each stage's
    pick kept (``selection.json`` beside them)."""
    models: dict[str, dict] = {}
    for stage in stages:
        d = runs_root / stage
        sel = json.loads((d / "selection.json").read_text()) if (d / "selection.json").exists() else {}
        for hist in sorted(d.glob("*_s*/history.json")):
            policy, _, seed = hist.parent.name.rpartition("_s")
            kept_seed = sel.get(policy, {}).get("picked_seed")
            entry = {"stage": stage, "seed": int(seed), "kept": kept_seed is not None and str(kept_seed) == seed,
                     "run": f"{runs_root.name}/{stage}/{hist.parent.name}",
                     "curves": _run_curves(json.loads(hist.read_text()))}
            models.setdefault(f"policy_{policy}", {"runs": []})["runs"].append(entry)
    if not models:
        raise FileNotFoundError(f"no runs/<stage>/<policy>_s<seed>/history.json under {runs_root} for {stages}")
    return {"format": "semanticbc-curves/1",
            "note": "training curves of the shipped policy pair's fine-tunes (autonomy/configs/train_all.sh steps "
                    "2-5), reduced from their runs' history.json by `python -m experiments.curves collect`",
            "models": models}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.curves", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help=f"reduce the policy runs' histories to {CURVES_FILE}")
    c.add_argument("--runs", default="runs", help="the runs folder")
    c.add_argument("--out", default=CURVES_FILE)
    a = p.parse_args(argv)
    try:
        data = collect(Path(a.runs))
    except FileNotFoundError as e:
        print(f"experiments.curves: error: {e}", file=sys.stderr)
        return 2
    Path(a.out).write_text(json.dumps(data, indent=1) + "\n")
    n = sum(len(m["runs"]) for m in data["models"].values())
    print(f"{a.out}: {n} runs of {sorted(data['models'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
