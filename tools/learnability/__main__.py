"""``python -m tools.learnability``: can the score head learn a choice the scene shows?

Trains a small forecaster on the choice family (:mod:`tools.learnability.family`) once per
``finetune.score_norm`` value and plots its scores against the visible cue
(``plots/learnability.png``, the README's figure; ``tests/test_learnability.py`` holds the
check).

    python -m tools.learnability --out plots/learnability.png [--cue deceleration|lane]
        [--norm none --norm batch] [--modes 2] [--steps 300] [-S finetune.lr=0.001]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from decamp.model.forecast import ScoreNorm
from decamp.params import DEFAULT_PARAMS_FILE, ParamsError, load_params
from tools.learnability.family import Cue
from tools.learnability.probe import CheckSetup, learnability_figure, train_on_family


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.learnability", description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("plots/learnability.png"), help="PNG")
    parser.add_argument("--cue", choices=list(Cue), default=Cue.DECELERATION.value)
    parser.add_argument(
        "--norm", action="append", choices=list(ScoreNorm), help="score_norm of a panel"
    )
    parser.add_argument("--modes", type=int, default=2, help="K worlds")
    parser.add_argument("--steps", type=int, default=300, help="optimizer steps")
    parser.add_argument("--train-scenes", type=int, default=512)
    parser.add_argument("--val-scenes", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0, help="family draw, init, batch order")
    parser.add_argument("--params", type=Path, default=DEFAULT_PARAMS_FILE)
    parser.add_argument("-S", "--set", dest="set_", action="append", default=[])
    args = parser.parse_args(argv)
    batch = min(CheckSetup.batch_size, args.train_scenes)
    setup = CheckSetup(
        args.cue, args.modes, args.train_scenes, args.val_scenes, args.steps, batch, args.seed
    )
    results = {}
    for value in args.norm or list(ScoreNorm):
        try:
            p = load_params(args.params, [*args.set_, f"finetune.score_norm={value}"])
        except ParamsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        result = train_on_family(p.model, p.finetune, setup)
        m = result.metrics
        print(
            f"score_norm={value}: Top1Hit {m['Top1Hit']:.3f} (MajorityShare "
            f"{m['MajorityShare']:.3f}), ScoreCE {m['ScoreCE']:.3f} (MarginalCE "
            f"{m['MarginalCE']:.3f}), WorldSpread {m['WorldSpread']:.1f} m"
        )
        results[f"score_norm={value}"] = result
    print(f"wrote {learnability_figure(results, args.cue, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
