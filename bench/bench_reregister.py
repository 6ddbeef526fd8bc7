"""Does registering again from the pose found (as a prior) raise Registration Recall?

    python bench/bench_reregister.py --metadata datasets/synth-v1w/metadata/test.pkl --every 20 --rounds 3 \
        --out bench/results/reregister_synth_test.json

Every pair of the subsample is registered as stored (the ``near`` protocol), then ``--rounds - 1`` times more,
each time with the previous round's pose as ``T_init`` (the cloud moved into that camera's frame and cropped to
its frustum, the pose composed back). The rows are the published metrics of each round's pose, and of the best
of the rounds by the search's key (accepted, pose found, most inliers). Every registration of a pair is computed
once and shared by the rows.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

from m23d_infer import Registrar
from m23d_infer.evaluate import evaluate
from m23d_infer.tables import text_table


class _Rounds:
    """A registrar whose ``register`` answers with round ``pick`` (or the best, ``pick=None``) of a pair's rounds."""

    def __init__(self, registrar: Registrar, rounds: int) -> None:
        self.registrar, self.rounds, self.pick, self.cache = registrar, rounds, 0, {}
        self.info = registrar.info

    def _all(self, image, cloud, K, **kwargs) -> list:
        key = hashlib.sha1(image.tobytes() + cloud.tobytes()).hexdigest()
        if key not in self.cache:
            regs = [self.registrar.register(image, cloud, K, **kwargs)]
            while len(regs) < self.rounds and regs[-1].pose_found:
                regs.append(self.registrar.register(image, cloud, K, T_init=regs[-1].T_cam_from_cloud, **kwargs))
            self.cache[key] = regs
        return self.cache[key]

    def register(self, image, cloud, K, **kwargs):
        regs = self._all(image, cloud, K, **kwargs)
        if self.pick is None:
            return max(regs, key=lambda r: (r.success, r.pose_found, r.num_inliers))
        return regs[min(self.pick, len(regs) - 1)]  # no pose found: that round's answer stands


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--metadata", required=True)
    p.add_argument("--model", default=None, help="ONNX model (default: the bundled one)")
    p.add_argument("--every", type=int, default=20)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="JSON summary")
    args = p.parse_args(argv)
    if args.rounds < 2:
        p.error("--rounds must be at least 2 (round 1 is the plain registration)")
    wrapped = _Rounds(Registrar(args.model, num_threads=args.threads), args.rounds)
    rows, cells = [], {}
    for pick in [*range(args.rounds), None]:
        wrapped.pick = pick
        report = evaluate(args.metadata, wrapped, every=args.every, progress=pick == 0)
        accepted = [p for p in report.pairs if p.registrar_success]
        name = "best of rounds" if pick is None else f"round {pick + 1}"
        wrong = sum(not p.registered for p in accepted)
        cell = {**report.mean.to_dict(), "accepted": len(accepted), "accepted_wrong": wrong}
        cells[name] = cell
        rates = [f"{100 * cell[k]:.1f}" for k in ("ir", "fmr", "rr")]
        rows.append([name, *rates, f"{cell['accepted']} ({cell['accepted_wrong']})"])
    print(text_table(["poses", "IR %", "FMR %", "RR %", "accepted (wrong)"], rows))
    print(f"\n{len(report.pairs)} pairs of {args.metadata} (every {args.every}th)")
    if args.out:
        Path(args.out).write_text(json.dumps({"metadata": args.metadata, "every": args.every, "rows": cells}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
