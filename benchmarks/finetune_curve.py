"""The paper's workflow, measured: pre-trained on synthetic frames (the shipped detector), then
fine-tuned on a few hand-labelled frames of a shifted look brought in through ``import-coco``.

A pool of shifted-look frames (``--pool``, e.g. rendered with benchmarks/configs/gen_shifted_look.yaml
and another seed than the test set) stands for the lab's own frames: its TEP labels are written as
COCO keypoints (the format CVAT / Label Studio export) with a human-like labelling error
(``--label-noise-px``, Gaussian per axis), then for each N in ``--sizes`` the first N frames are
imported with ``colibri-train import-coco``, the shipped detector is fine-tuned on them
(``colibri-train tep --init shipped``) and evaluated on the test set (``--test``) with
``colibri-train eval tep`` (coarse-to-fine, as the runtime). N = 0 is the shipped detector.

    python benchmarks/finetune_curve.py --pool data/shift_pool --test data/shift720 \
        --out out/finetune --sizes 25 50 --steps 200 --held-out-from 50

``--held-out-from K``: the pool's frames K.. (exact labels) join the test set(s), and only sizes <= K
are fine-tuned (BENCHMARKS.md's run: a 100-frame pool, K = 50).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np


def _run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    subprocess.run(cmd, check=True, env=env)


def write_noisy_coco(pool: Path, out_json: Path, noise_px: float, seed: int) -> int:
    """The pool's TEP labels as COCO keypoints, each moved by N(0, noise_px) per axis."""
    from colibri_train.coco import export_coco

    export_coco(pool, out_json)
    data = json.loads(out_json.read_text())
    rng = np.random.default_rng(seed)
    for a in data["annotations"]:
        kp = a.get("keypoints") or []
        if len(kp) >= 3 and kp[2] > 0:
            kp[0] += float(rng.normal(0, noise_px))
            kp[1] += float(rng.normal(0, noise_px))
    out_json.write_text(json.dumps(data))
    return len(data["images"])


def subset_coco(src: Path, dst: Path, n: int, start: int = 0) -> None:
    """The COCO file's images ``start .. start + n - 1`` (by id; ``n`` < 0: all from ``start``)."""
    data = json.loads(src.read_text())
    ordered = sorted(data["images"], key=lambda im: im["id"])
    images = ordered[start:] if n < 0 else ordered[start:start + n]
    keep = {im["id"] for im in images}
    data["images"] = images
    data["annotations"] = [a for a in data["annotations"] if a["image_id"] in keep]
    dst.write_text(json.dumps(data))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pool", type=Path, required=True, help="shifted-look frames standing for the lab's own")
    ap.add_argument("--test", type=Path, nargs="+", required=True, help="held-out shifted-look test set(s)")
    ap.add_argument("--held-out-from", type=int, default=None,
                    help="the pool's frames from this index on: a further test set (exact labels), never tuned on")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--sizes", type=int, nargs="+", default=[25, 50, 100])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--label-noise-px", type=float, default=0.5)
    ap.add_argument("--camera", type=Path, default=Path("benchmarks/configs/camera_shifted.yaml"))
    ap.add_argument("--max-test-frames", type=int, default=200)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    bin_dir = Path(sys.executable).parent
    ct = str(bin_dir / "colibri-train")
    coco = a.out / "pool_coco.json"
    n_pool = write_noisy_coco(a.pool, coco, a.label_noise_px, seed=0)
    tests = list(a.test)
    if a.held_out_from is not None:
        n_pool = min(n_pool, a.held_out_from)
        held = a.out / "held_out"
        if not (held / "labels.jsonl").is_file():
            from colibri_train.coco import export_coco

            exact = a.out / "pool_exact_coco.json"
            export_coco(a.pool, exact)
            subset_coco(exact, a.out / "held_out_coco.json", -1, start=a.held_out_from)
            _run([ct, "import-coco", str(a.out / "held_out_coco.json"), str(a.pool), str(held),
                  "--camera", str(a.camera), "--v0", "negative"])
        tests.append(held)
    results = []
    for n in [0] + [s for s in a.sizes if s <= n_pool]:
        run = a.out / f"ft_{n:03d}"
        ev = a.out / f"eval_{n:03d}.json"
        if n == 0:
            ckpt = "shipped"
        else:
            sub = a.out / f"coco_{n:03d}.json"
            subset_coco(coco, sub, n)
            data = a.out / f"data_{n:03d}"
            if not (data / "labels.jsonl").is_file():
                _run([ct, "import-coco", str(sub), str(a.pool), str(data), "--camera", str(a.camera),
                      "--v0", "negative"])
            if not (run / "best.pt").is_file():
                _run([ct, "tep", "--config", "configs/train/shipped/tep.yaml", "--data", str(data), "--out", str(run),
                      "--init", "shipped", "--steps", str(a.steps), "--lr", "3e-4", "--val-every", str(a.steps),
                      "--no-progress"] + (["--resume"] if (run / "last.pt").is_file() else []))
            ckpt = str(run / "best.pt")
        if not ev.is_file():
            _run([ct, "eval", "tep", "--ckpt", ckpt, *[x for t in tests for x in ("--data", str(t))],
                  "--coarse-to-fine", "--coarse-fallback",
                  "--crop-size", "128x128", "--max-frames", str(a.max_test_frames), "--json", str(ev)])
        results.append({"labelled_frames": n, **json.loads(ev.read_text())})
    (a.out / "curve.json").write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
