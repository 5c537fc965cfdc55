"""How faithful the ground-truth labels of recognition precision are, measured where the truth is known.

    python benchmarks/labelling.py WORK [--neighbors 0 5 10] [--radius 3] [--queries DATASET ...]
        [--match-truth] [--radii 3 4 5 6 8]

Recognition precision labels a query keypoint from the query's GT pose: the landmark of a map point
projecting within `radius` pixels, among the points seen by the `neighbors` reference images nearest to
the query (0: every point, occluded ones too). On a reference image the true label of each keypoint is
known (its triangulated 3D point's landmark, else 0), so the same rule is applied to every reference
image, leaving the image itself out of the visibility test, and compared with the true labels. The
agreement is the precision a recognizer that reproduced the training labels exactly would score.

The reference keypoints are the very detections the points were triangulated from, so that check is
optimistic for queries. `--queries` measures what a query adds: each query is matched to the reference
image nearest to its GT pose (the map's matcher, confidence >= 0.5, no geometric filter), and for each
match to a keypoint with a 3D point it reports how far that point projects, under the query's GT pose,
from the query keypoint, beside the same distance for the reference keypoint under its own pose. The
share within `radius` is the share of true correspondences the projection rule can label.

`--match-truth` labels each query as a reference keypoint is labelled: the query is matched to its 10
nearest reference images with the mapping matcher (confidence >= 0.1), matches are verified with the
epipolar constraint under the GT poses (4 px, as in mapping), and a query keypoint takes the landmark
its matched reference keypoints' 3D points vote for, else 0. It then reports how well the projection
rule agrees with these labels for each visibility neighbour count and radius, and (`--recognizer`) how
often WORK's recognizer predicts each of the two labels: against the projection rule (the precision@1 of
`pram evaluate`), against the matched labels, and on the keypoints where the two rules agree.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from pram.work import WorkDir


def agreement(work: WorkDir, neighbors: list[int], radius: float) -> dict[int, dict[str, float]]:
    """Agreement with the true labels for each visibility neighbour count (the WORK is read once)."""
    import pycolmap
    from pram.geometry import Camera
    from pram.recognition.labels import labelled_points, scene_models
    from pram.recognition.precision import query_labels
    from pram.recognition.samples import load_reference_samples
    points = labelled_points(work)
    samples = {s.name: s for s in load_reference_samples(work)}
    models = scene_models(work)
    recs = {i: pycolmap.Reconstruction(str(d)) for i, d in enumerate(models.values())}
    views = points.views
    counts = {n: {"agree": 0, "labelled": 0, "total": 0} for n in neighbors}
    for j, name in enumerate(views.names):
        scene = int(views.scene[j])
        s = samples.get(name) or samples.get(f"{points.scene_names[scene]}/{name}")
        if s is None:
            continue
        rec = recs[scene]
        img = rec.find_image_with_name(name)
        m = np.asarray(img.cam_from_world().matrix())
        K = Camera.from_pycolmap(rec.cameras[img.camera_id]).K
        for n in neighbors:
            xyz, lab = points.visible_from(scene if len(models) > 1 else None, m[:, :3], m[:, 3], n,
                                           exclude_view=j)
            gt = query_labels(s.keypoints, xyz, lab, K, m[:, :3], m[:, 3], s.image_size, radius)
            c = counts[n]
            c["agree"] += int((gt == s.labels).sum())
            c["labelled"] += int((gt > 0).sum())
            c["total"] += len(gt)
    return {n: {"agreement": c["agree"] / max(c["total"], 1), "labelled_share": c["labelled"] / max(c["total"], 1),
                "keypoints": c["total"]} for n, c in counts.items()}


def _plain(ds, name: str) -> str:
    """A reference image's name in its dataset (multi-scene models prefix it with the scene)."""
    return name[len(ds.prefix):] if ds.prefix and name.startswith(ds.prefix) else name


def query_consistency(work: WorkDir, dataset_paths: list[Path], min_score: float = 0.5) -> dict[str, np.ndarray]:
    """Distances (px) between matched keypoints and the projection of their 3D point: 'query' under
    the queries' GT poses, 'reference' under the reference images' own poses."""
    import pycolmap
    from pram.datasets.layout import load_datasets
    from pram.features.io import read_features
    from pram.localization.localizer import Localizer
    from pram.recognition.labels import labelled_points, scene_models
    loc = Localizer.from_work(work)
    loc.matcher.min_score = min_score
    datasets = load_datasets(dataset_paths)
    models = scene_models(work)
    points = labelled_points(work)
    out: dict[str, list[float]] = {"query": [], "reference": []}
    for ds in datasets:
        scene = ds.name if len(datasets) > 1 else None
        rec = pycolmap.Reconstruction(str(models[ds.name] if ds.name in models else next(iter(models.values()))))
        images = {im.name: im for im in rec.images.values()}  # names as in features.h5
        for q in ds.queries:
            if q not in ds.poses:
                continue
            pq = ds.poses[q]
            # the nearest camera centre, whatever its viewing direction
            near = points.nearest_views(scene, pq.R, pq.t, 1, max_angle_deg=180.0)
            if not near or _plain(ds, points.views.names[near[0]]) not in ds.poses:
                continue
            ref = points.views.names[near[0]]
            fq = loc.extractor.extract(ds.read_image(q))
            fr = read_features(work.features, ref)
            idx = np.asarray(loc.matcher.match(fq, fr).indices).reshape(-1, 2)
            img, pr, cam = images[ref], ds.poses[_plain(ds, ref)], ds.cameras[_plain(ds, ref)]
            for a, b in idx:
                p2d = img.points2D[int(b)]
                if not p2d.has_point3D():
                    continue
                X = rec.points3D[p2d.point3D_id].xyz
                for key, pose, K, kp in (("query", pq, ds.cameras[q].K, fq.keypoints[a]),
                                         ("reference", pr, cam.K, fr.keypoints[b])):
                    x = K @ (pose.R @ X + pose.t)
                    out[key].append(float(np.linalg.norm(x[:2] / x[2] - kp)))
    return {k: np.asarray(v) for k, v in out.items()}


def matched_labels(work: WorkDir, dataset_paths: list[Path], num_views: int = 10) -> list[dict]:
    """Per query: its features and the labels it would get as a reference image (see the module doc)."""
    from pram.config import MatcherConfig, ReconstructionConfig
    from pram.datasets.layout import load_datasets
    from pram.localization.localizer import Localizer
    from pram.mapping.reconstruction import fundamental_from_poses, sampson_distance
    from pram.recognition.labels import labelled_points
    from pram.recognition.samples import load_reference_samples, sample_features
    loc = Localizer.from_work(work)
    loc.matcher.min_score = MatcherConfig().min_score
    epipolar_px = ReconstructionConfig().epipolar_threshold_px
    datasets = load_datasets(dataset_paths)
    points = labelled_points(work)
    samples = {s.name: s for s in load_reference_samples(work)}
    views = points.views
    out = []
    for ds in datasets:
        scene = ds.name if len(datasets) > 1 else None
        for q in ds.queries:
            if q not in ds.poses:
                continue
            pq = ds.poses[q]
            fq = loc.extractor.extract(ds.read_image(q))
            votes: list[dict[int, int]] = [{} for _ in range(len(fq))]
            for j in points.nearest_views(scene, pq.R, pq.t, num_views):
                name = views.names[j]
                s, plain = samples.get(name), _plain(ds, name)
                if s is None or plain not in ds.poses:
                    continue
                idx = np.asarray(loc.matcher.match(fq, sample_features(s)).indices).reshape(-1, 2)
                if not len(idx):
                    continue
                F = fundamental_from_poses(ds.cameras[plain], ds.poses[plain], ds.cameras[q], pq)
                ok = sampson_distance(F, s.keypoints[idx[:, 1]] + 0.5, fq.keypoints[idx[:, 0]] + 0.5) <= epipolar_px
                for a, b in idx[ok]:
                    label = int(s.labels[b])
                    if label > 0:
                        votes[a][label] = votes[a].get(label, 0) + 1
            truth = np.array([max(v, key=v.get) if v else 0 for v in votes], np.int64)
            out.append({"scene": scene, "pose": pq, "K": ds.cameras[q].K, "features": fq, "truth": truth})
    return out


def rule_agreement(work: WorkDir, queries: list[dict], neighbors: list[int], radii: list[float]) -> list[dict]:
    """Agreement of the projection rule with the matched labels, per (neighbours, radius)."""
    from pram.recognition.labels import labelled_points
    from pram.recognition.precision import query_labels
    points = labelled_points(work)
    rows = []
    for n in neighbors:
        for r in radii:
            agree = zero = total = 0
            for q in queries:
                f, pose = q["features"], q["pose"]
                xyz, lab = points.visible_from(q["scene"], pose.R, pose.t, n)
                gt = query_labels(f.keypoints, xyz, lab, q["K"], pose.R, pose.t, f.image_size, r)
                agree += int((gt == q["truth"]).sum())
                zero += int((gt == 0).sum())
                total += len(gt)
            rows.append({"neighbors": n, "radius": r, "agreement": agree / max(total, 1),
                         "zero_share": zero / max(total, 1)})
    return rows


def recognizer_agreement(work: WorkDir, queries: list[dict]) -> dict[str, float]:
    """Precision@1 of WORK's recognizer (the localizer's keypoint sets, the evaluation's label rule)
    against the projection labels, against the matched labels, and on the keypoints where they agree."""
    from pram.config import PramConfig
    from pram.localization.localizer import Localizer
    from pram.recognition.labels import labelled_points
    from pram.recognition.precision import labels_and_predictions
    loc = Localizer.from_work(work)
    ev = PramConfig().evaluation
    points = labelled_points(work)
    rule, truth, pred = [], [], []
    for q in queries:
        gt, p = labels_and_predictions(loc.recognizer, points, q["features"], q["K"], q["pose"].R, q["pose"].t,
                                       q["scene"], radius_px=ev.recognition_radius_px,
                                       visibility_neighbors=ev.recognition_visibility_neighbors,
                                       max_tokens=loc.cfg.recognition_max_keypoints)
        rule.append(gt)
        truth.append(q["truth"])
        pred.append(p)
    rule, truth, pred = map(np.concatenate, (rule, truth, pred))
    same = rule == truth
    return {"vs_rule": float(np.mean(pred == rule)), "vs_matched": float(np.mean(pred == truth)),
            "rules_agree_share": float(np.mean(same)), "where_rules_agree": float(np.mean(pred[same] == rule[same])),
            "where_rules_agree_labelled": float(np.mean((pred == rule)[same & (rule > 0)])),
            "keypoints": int(len(rule))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--neighbors", type=int, nargs="+", default=[0, 5, 10])
    ap.add_argument("--radius", type=float, default=3.0)
    ap.add_argument("--queries", type=Path, nargs="*", default=[], help="dataset folders of the WORK's queries")
    ap.add_argument("--match-truth", action="store_true", help="compare the rule with matched labels (needs --queries)")
    ap.add_argument("--radii", type=float, nargs="+", default=[3, 4, 5, 6, 8])
    ap.add_argument("--recognizer", action="store_true",
                    help="with --match-truth: the recognizer's precision@1 against both labellings")
    args = ap.parse_args()
    from pram import PramError
    work = WorkDir(args.work)
    try:
        rows = list(agreement(work, args.neighbors, args.radius).items())
    except PramError as e:
        sys.exit(f"error: {e}")
    print("| visibility neighbours | agreement with the true labels | labelled share | keypoints |")
    print("|---|---|---|---|")
    for n, r in rows:
        print(f"| {n or 'all points'} | {r['agreement']:.3f} | {r['labelled_share']:.3f} | {r['keypoints']:,} |")
    if args.queries:
        try:
            d = query_consistency(work, args.queries)
        except PramError as e:
            sys.exit(f"error: {e}")
        print("\n| keypoint vs projection of its 3D point | matches | median px | within radius | within 5 px | 90th pct px |")
        print("|---|---|---|---|---|---|")
        for key in ("reference", "query"):
            v = d[key]
            if len(v):
                print(f"| {key} (GT pose) | {len(v):,} | {np.median(v):.2f} | {np.mean(v <= args.radius):.3f} "
                      f"| {np.mean(v <= 5):.3f} | {np.percentile(v, 90):.1f} |")
        if args.match_truth:
            try:
                queries = matched_labels(work, args.queries)
            except PramError as e:
                sys.exit(f"error: {e}")
            zero = np.mean(np.concatenate([q["truth"] for q in queries]) == 0)
            print(f"\nmatched labels: {len(queries)} queries, label-0 share {zero:.3f}\n")
            print("| visibility neighbours | radius px | agreement with the matched labels | label-0 share |")
            print("|---|---|---|---|")
            for r in rule_agreement(work, queries, args.neighbors, args.radii):
                print(f"| {r['neighbors'] or 'all points'} | {r['radius']:g} | {r['agreement']:.3f} | {r['zero_share']:.3f} |")
            if args.recognizer:
                a = recognizer_agreement(work, queries)
                print("\n| recognizer precision@1 against | value |\n|---|---|")
                print(f"| the projection rule (pram evaluate) | {a['vs_rule']:.3f} |")
                print(f"| the matched labels | {a['vs_matched']:.3f} |")
                print(f"| both, on the {a['rules_agree_share']:.1%} of keypoints where they agree | "
                      f"{a['where_rules_agree']:.3f} (labelled ones: {a['where_rules_agree_labelled']:.3f}) |")


if __name__ == "__main__":
    main()
