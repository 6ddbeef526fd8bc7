"""Pre-screen models on fixed subsets of the synthetic and real splits before the full evaluation.

    python bench/prescreen.py --model bundled=m23d_infer/assets/m23d_lite.onnx --model own=runs/lite-own/m.onnx \
        --json docs/training/lite-own/prescreen.json

Every model is evaluated (``m23d_infer.evaluate.evaluate``, one thread, the acceptance rule the model carries) on
the same even subsamples (``SUBSETS``; ``--subset NAME=METADATA:EVERY`` replaces them): synth-v1 test, RedKitchen's
held-out views with their fragments, their TSDF fragments (``m23d data real --fusion tsdf``) and their own depth
(``m23d data own-depth``), and TUM fr1/rpy (the real val split, a room never trained on) with the same three. A
subset whose metadata is missing is skipped with a note. The table
gives IR / FMR / RR in % (mean over scenes) and accepted (wrong) poses; the JSON each subset's summary.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from m23d_infer import Registrar
from m23d_infer.evaluate import evaluate
from m23d_infer.io.json_values import json_safe
from m23d_infer.tables import markdown_table


@dataclass(frozen=True)
class Subset:
    name: str
    metadata: str
    every: int

    @classmethod
    def parse(cls, text: str) -> "Subset":
        """``NAME=METADATA:EVERY`` -> Subset (ValueError on a malformed item)."""
        name, sep, rest = text.partition("=")
        metadata, colon, every = rest.rpartition(":")
        if not (sep and colon and name and metadata and every.isdigit() and int(every) >= 1):
            raise ValueError(f"--subset takes NAME=METADATA:EVERY (EVERY >= 1), got {text!r}")
        return cls(name, metadata, int(every))


#: The default subsets: every k-th pair of each split (an even subsample over its scenes).
SUBSETS = (
    Subset("synth-v1 test", "datasets/synth-v1w/metadata/test.pkl", 10),
    Subset("val_kitchen", "datasets/real/metadata/val_kitchen.pkl", 2),
    Subset("val_kitchen own depth", "datasets/real/metadata/val_kitchen_own.pkl", 2),
    Subset("val_kitchen TSDF", "datasets/real-tsdf/metadata/val_kitchen.pkl", 2),
    Subset("TUM val", "datasets/real/metadata/val.pkl", 10),
    Subset("TUM val own depth", "datasets/real/metadata/val_own.pkl", 6),
    Subset("TUM val TSDF", "datasets/real-tsdf/metadata/val.pkl", 10),
)


def prescreen(models: dict[str, str], subsets=SUBSETS, threads: int = 1) -> dict:
    """{model name: {"model": path, subset name: summary dict}} (``EvalReport.summary_dict``), the missing subsets
    left out."""
    out: dict = {}
    for name, path in models.items():
        registrar = Registrar(path, num_threads=threads)
        out[name] = {"model": path}
        for s in subsets:
            if not Path(s.metadata).is_file():
                continue
            rep = evaluate(s.metadata, registrar, progress=False, every=s.every, out_pairs=False)
            out[name][s.name] = {"every": s.every, **rep.summary_dict()}
    return out


def table(results: dict, subsets=SUBSETS) -> str:
    """Markdown: one row per model, one column per subset present: IR / FMR / RR %, accepted (wrong)."""
    present = [s for s in subsets if any(s.name in r for r in results.values())]
    head = ["model"] + [f"{s.name}, every {s.every} ({_pairs(results, s.name)})" for s in present]
    rows = []
    for name, r in results.items():
        cells = [name]
        for s in present:
            if s.name not in r:
                cells.append("–")
                continue
            m, a = r[s.name]["mean"], r[s.name]["acceptance"]
            cells.append(
                f"{100 * m['ir']:.1f} / {100 * m['fmr']:.1f} / {100 * m['rr']:.1f}, "
                f"{a['accepted']} ({a['accepted_wrong']})"
            )
        rows.append(cells)
    return markdown_table(head, rows)


def _pairs(results: dict, subset: str) -> int:
    return next(r[subset]["acceptance"]["pairs"] for r in results.values() if subset in r)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", action="append", required=True, metavar="NAME=ONNX", help="a model to screen")
    p.add_argument("--subset", action="append", default=None, metavar="NAME=METADATA:EVERY", help="replaces SUBSETS")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None, help="write the summaries here")
    args = p.parse_args(argv)
    models = {}
    for item in args.model:
        name, sep, path = item.partition("=")
        if not (sep and name and path):
            p.error(f"--model takes NAME=ONNX, got {item!r}")
        models[name] = path
    try:
        subsets = tuple(Subset.parse(s) for s in args.subset) if args.subset else SUBSETS
    except ValueError as exc:
        p.error(str(exc))
    for s in subsets:
        if not Path(s.metadata).is_file():
            print(f"note: {s.metadata} not found, subset {s.name!r} skipped", file=sys.stderr)
    results = prescreen(models, subsets, args.threads)
    print(table(results, subsets))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        record = {"subsets": [vars(s) for s in subsets], "models": results}
        Path(args.json).write_text(json.dumps(json_safe(record), indent=1, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
