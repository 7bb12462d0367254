"""The simulator's output is frozen (issue 25): a seeded demo generates the same bytes as the reference.

tests/data/sim_identity_hashes.json holds the SHA-256 of every file a tiny seeded demo (two scenes of
one second, the second rainy: 22 LiDAR sweeps with their radar sweeps) generated with the simulator as
of commit 6ddcde4, before the speed work. Any change to the samples, sweeps, tables or maps fails here.
If the output is meant to change (and SIM_VERSION is bumped with it), regenerate the reference:

    .venv/bin/python tests/test_sim_identity.py --write
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

REFERENCE = Path(__file__).parent / "data" / "sim_identity_hashes.json"
SEED = 5
SECONDS = 1.0
SCENES = 2


def generated_hashes(out: Path, jobs: int = 1) -> dict[str, str]:
    from lirafusion.sim.datasets import generate, preset_config, with_duration

    cfg = with_duration(preset_config("demo", n_scenes=SCENES), SECONDS)
    root = generate(cfg, out, seed=SEED, progress=False, jobs=jobs)
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock"}


def test_seeded_demo_is_byte_identical_to_the_reference(tmp_path: Path) -> None:
    ref = json.loads(REFERENCE.read_text())
    got = generated_hashes(tmp_path / "demo")
    assert sum(k.endswith(".pcd.bin") for k in got) == 22 and any(k.endswith(".pcd") for k in got)
    missing, extra = sorted(set(ref) - set(got)), sorted(set(got) - set(ref))
    assert not missing and not extra, f"files missing {missing[:5]}, unexpected {extra[:5]}"
    differ = sorted(k for k in ref if ref[k] != got[k])
    assert not differ, f"{len(differ)} of {len(ref)} files differ from the reference, e.g. {differ[:5]}"


def main() -> None:
    ap = argparse.ArgumentParser(description="Write the reference hashes from the simulator in this tree.")
    ap.add_argument("--write", action="store_true", help=f"write {REFERENCE}")
    ap.add_argument("--out", type=Path, default=REFERENCE, help="where to write (default: the fixture)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        hashes = generated_hashes(Path(tmp) / "demo")
    if not args.write:
        json.dump(hashes, sys.stdout, indent=1)
        return
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(hashes, indent=1, sort_keys=True) + "\n")
    print(f"{len(hashes)} file hashes written to {args.out}")


if __name__ == "__main__":
    main()
