"""Bit-for-bit A/B of two checkouts on one CPU process: the same tiny pipeline (download,
transform, mask, pre-training, fine-tuning from it) run by each checkout's own ``decamp`` and
``params.yaml`` (with :data:`tests.conftest.TINY` and :data:`EPOCHS` laid on top), then every
tensor of the two pre-trained and the two fine-tuned models compared with ``torch.equal``.
A refactor that must not change the default's single-process results passes only if every
tensor is equal. Run by hand, never by a test:

    python benchmarks/bits_ab.py --a /path/to/main/checkout --b . --work /tmp/bits-ab

It prints one JSON line: per model, the tensors compared and the names of those that differ.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import ab  # benchmarks/ab.py, beside this script
import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from tests.conftest import TINY, merge  # noqa: E402

#: Two epochs of each stage, so a second epoch (its reseeding, the schedule) is compared too.
EPOCHS = {"pretrain": {"epochs": 2}, "finetune": {"epochs": 2}}
MODELS = ("pretrain", "finetune-pretrained")


def _decamp(checkout: Path, work: Path, *args: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(checkout), CUDA_VISIBLE_DEVICES="")
    cmd = [sys.executable, "-m", "decamp", *args]
    done = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{checkout}: {' '.join(args)} failed:\n{done.stdout}\n{done.stderr}")


def pipeline(checkout: Path, work: Path) -> None:
    """The tiny pipeline in ``work`` with ``checkout``'s code and params (the CLI defaults)."""
    work.mkdir(parents=True, exist_ok=True)
    params = merge(merge(yaml.safe_load((checkout / "params.yaml").read_text()), TINY), EPOCHS)
    (work / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    for split in ("train", "val"):
        _decamp(checkout, work, "download", "--split", split, "--no-progress")
        _decamp(checkout, work, "transform", "--split", split, "--workers", "1", "--no-progress")
    _decamp(checkout, work, "mask")
    _decamp(checkout, work, "pretrain", "--no-progress", "--device", "cpu")
    _decamp(checkout, work, "finetune", "--no-progress", "--device", "cpu")


def compare(a: Path, b: Path) -> dict[str, Any]:
    """Per model: tensors compared, and the names of those not ``torch.equal``."""
    out: dict[str, Any] = {}
    for name in MODELS:
        sa = torch.load(a / "models" / f"{name}.pt", weights_only=True)["model"]
        sb = torch.load(b / "models" / f"{name}.pt", weights_only=True)["model"]
        differ = sorted(k for k in sa.keys() | sb.keys() if k not in sa or k not in sb)
        differ += sorted(k for k in sa.keys() & sb.keys() if not torch.equal(sa[k], sb[k]))
        out[name] = {"tensors": len(sa), "differ": differ}
    return out


def main() -> None:
    parser = ab.checkouts_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True)
    args = parser.parse_args()
    work = args.work.resolve()
    for tag, checkout in (("a", args.a), ("b", args.b)):
        pipeline(checkout.resolve(), work / tag)
    result = compare(work / "a", work / "b")
    result["equal"] = all(not r["differ"] for r in result.values())
    print(json.dumps(result))


if __name__ == "__main__":
    main()
