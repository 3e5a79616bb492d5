"""Keypoint detectors on funnelled garments, against the simulator's truth, per keypoint.

The flat-shirt numbers of bench/keypoint_error.py are lower bounds: a funnelled shirt is
wrinkled, its collar bunched, a sleeve sometimes folded back. This bench reads views saved
with the simulator's keypoints (no simulation here; a fit is ~0.5 s), either a fold
table's run (any detector since session 16; before, the truth detector's) or a funnel
table's final views:

    python bench/fold_table.py --n 20 --starts funnel --out runs/fold_table
    python bench/keypoint_funnelled.py runs/fold_table
    python bench/funnel_table.py --kinds hard --categories ""     # writes runs/funnel_table_images
    python bench/keypoint_funnelled.py runs/funnel_table_images/shirt_hard_both [--min-iou 0.75]

For each task, the funnelled view (fold table: ``images/NNN_funnel_before.png``,
``_before_depth.npy`` and the simulator's keypoints, ``NNN_funnel_truth_keypoints.json``,
or, in older truth-detector runs, the ones the folds used, ``NNN_funnel_keypoints.json``;
funnel table: ``NNN_final.png``, ``_final_depth.npy``,
``_final_keypoints.json``), it runs the template and learned detectors on the same view and
prints, per keypoint, the mean and largest distance on the table (cm) and the mean offset
along the body axis (+: towards the waist), then one summary line. ``--min-iou`` keeps the
views whose IoU reached it (a funnel table's final views; a fold table's start at 0.75).
The garment is the saved truth's (shirts, pants: `funnels eval fold --tasks pants.npz
--images --out F`, then this on F); the learned detector runs where its category has a
checkpoint (only shirts ship one).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from funnels.perception.keypoint_model import KeypointError, KeypointModel, mirror_name, names_for
from funnels.robots.base import Observation
from funnels.robots.sim.camera import CameraConfig, make_camera
from funnels.skills.keypoints import default_checkpoint, detect_keypoints, mark_keypoints

DETECTORS = ("template", "learned")


def views(folder: Path, min_iou: float = 0.0):
    """(task, observation, truth points {name: (3,)}, fold succeeded or None, category) per
    saved funnelled view with the simulator's keypoints."""
    outcome = {}
    if (folder / "folds.csv").exists():
        with (folder / "folds.csv").open() as fh:
            outcome = {int(r["index"]): r["success"] == "True" for r in csv.DictReader(fh) if r["start"] == "funnel"}
    # A fold table's view: the simulator's keypoints (saved since session 16), or, in older
    # runs with the truth detector, the keypoints the folds used.
    images = folder / "images"
    saved = [(p, "funnel_before", "funnel_before_depth") for p in sorted(images.glob("*_funnel_truth_keypoints.json"))]
    saved += [(p, "funnel_before", "funnel_before_depth") for p in sorted(images.glob("*_funnel_keypoints.json"))
              if not (images / p.name.replace("_funnel_", "_funnel_truth_")).exists()]
    saved += [(p, "final", "final_depth") for p in sorted(folder.glob("*_final_keypoints.json"))]
    for path, image, depth_name in saved:
        task = int(path.name[:3])
        truth = json.loads(path.read_text())
        if truth.get("detector") != "truth" or truth.get("metrics", {}).get("iou", 1.0) < min_iou:
            continue
        rgb = cv2.cvtColor(cv2.imread(str(path.parent / f"{task:03d}_{image}.png")), cv2.COLOR_BGR2RGB)
        depth = np.load(path.parent / f"{task:03d}_{depth_name}.npy")
        camera = make_camera(CameraConfig(), rgb.shape[1])
        points = {n: np.asarray(p, dtype=np.float64) for n, p in truth["points"].items()}
        category = truth.get("category", "shirt")  # saved since session 11; shirts before
        yield task, Observation(rgb, depth, camera, 0.0), points, outcome.get(task), category


def draw(path: Path, obs: Observation, truth: dict, found: dict[str, dict]) -> None:
    """The view with the true keypoints (green rings) and each detector's (filled dots)."""
    colours = {"template": (255, 220, 0), "learned": (255, 0, 255)}

    def pixels(points: dict) -> dict:
        return dict(zip(points, obs.camera.table_to_pixel(np.asarray(list(points.values()))))) if points else {}

    img = mark_keypoints(obs.rgb.copy(), pixels(truth), (0, 200, 0), radius=7, filled=False, labels=False)
    for det, points in found.items():
        mark_keypoints(img, pixels(points), colours.get(det, (0, 255, 255)), radius=4, font_scale=0.35)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


#: The keypoints whose midpoints give a garment's body axis (top, then bottom).
AXIS = {"shirt": (("left_shoulder", "right_shoulder"), ("left_waist", "right_waist")),
        "pants": (("left_waist", "right_waist"), ("left_leg", "right_leg"))}


def main(folder: Path, min_iou: float = 0.0, drawn: Path | None = None) -> int:
    models: dict[str, KeypointModel | None] = {}  # per category; None: it has no learned checkpoint
    dist = {d: defaultdict(list) for d in DETECTORS}
    along = {d: defaultdict(list) for d in DETECTORS}
    refused = {d: 0 for d in DETECTORS}
    per_task = []
    count = 0
    categories = set()
    for task, obs, truth, ok, category in views(folder, min_iou):
        count += 1
        categories.add(category)
        names = names_for(category)
        if category not in models:
            ckpt = default_checkpoint(category)
            models[category] = KeypointModel.load(ckpt, category=category) if ckpt.exists() else None
        (t0, t1), (b0, b1) = AXIS.get(category, AXIS["shirt"])
        top, bottom = (truth[t0] + truth[t1]) / 2, (truth[b0] + truth[b1]) / 2
        axis = (bottom - top)[:2] / np.linalg.norm((bottom - top)[:2])
        row = [task, "ok" if ok else ("failed" if ok is not None else "?")]
        seen = {}
        for det in DETECTORS:
            if det == "learned" and models[category] is None:
                row.append("no checkpoint")
                continue
            try:
                kp = detect_keypoints(obs, detector=det, category=category, model=models[category])
            except KeypointError as exc:
                refused[det] += 1
                row.append(f"refused ({exc})"[:40])
                continue
            found = {n: np.asarray(p) for n, p in kp["points"].items()}
            # Sides named as seen by both; a detector that named them the other way round
            # is compared with its pairs swapped (the folds relabel by side anyway).
            mirror = {n: found[mirror_name(n)] for n in names}
            err = {n: float(np.linalg.norm((found[n] - truth[n])[:2])) for n in names}
            err_m = {n: float(np.linalg.norm((mirror[n] - truth[n])[:2])) for n in names}
            if sum(err_m.values()) < sum(err.values()):
                found, err = mirror, err_m
            for n in names:
                dist[det][n].append(100 * err[n])
                along[det][n].append(100 * float((found[n] - truth[n])[:2] @ axis))
            row.append(f"{100 * np.mean(list(err.values())):.1f}")
            seen[det] = found
        per_task.append(row)
        if drawn is not None:
            draw(drawn / f"{task:03d}.png", obs, truth, seen)
    if not count:
        print(f"no funnelled views with the simulator's keypoints in {folder} (run bench/fold_table.py "
              "--starts funnel, or bench/funnel_table.py, first)", file=sys.stderr)
        return 1
    print(f"{'task':>5} {'fold':>7} " + " ".join(f"{d + ' cm':>12}" for d in DETECTORS))
    for row in per_task:
        print(f"{row[0]:>5} {row[1]:>7} " + " ".join(f"{c:>12}" for c in row[2:]))
    print()
    print(f"{'keypoint':<16}" + "".join(f"{d + ' mean':>15}{'max':>7}{'along':>7}" for d in DETECTORS))
    for n in dict.fromkeys(n for d in DETECTORS for n in dist[d]):
        cells = ""
        for d in DETECTORS:
            v = dist[d][n]
            cells += (f"{np.mean(v):>15.1f}{np.max(v):>7.1f}{np.mean(along[d][n]):>+7.1f}" if v else f"{'-':>29}")
        print(f"{n:<16}{cells}")
    summary = ", ".join(f"{d} {np.mean([e for v in dist[d].values() for e in v]):.1f} cm ({refused[d]} refused)"
                        for d in DETECTORS if any(dist[d].values()))
    print(f"keypoint error on {count} funnelled hard {'/'.join(sorted(categories))} against the truth: {summary}")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, help="a fold table's --out, or a funnel table's images of one row")
    parser.add_argument("--min-iou", type=float, default=0.0, help="only views whose IoU reached it")
    parser.add_argument("--draw", type=Path, help="write each view with the true and detected keypoints here")
    args = parser.parse_args()
    sys.exit(main(args.folder, args.min_iou, args.draw))
