"""WORK/report.html: one self-contained page (images inline, plotly.js inline, no network)."""
from __future__ import annotations

import base64
import html
import io
import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from .datasets.layout import PosedDataset
from .io_utils import atomic_path
from .work import WorkDir

logger = logging.getLogger("pram")

STAGES = ("features", "recognition", "matching", "pose", "refinement")


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _img(src: str, alt: str) -> str:
    return f'<img src="{src}" alt="{html.escape(alt)}">'


def metrics_table(m: dict) -> str:
    rows = [("queries localized", f"{m['num_localized']} / {m['num_queries']}"),
            ("median translation error", f"{100 * m['median_translation_m']:.2f} cm"),
            ("median rotation error", f"{m['median_rotation_deg']:.2f} deg")]
    rows += [(f"recall at {k.replace('m_', ' m, ').replace('deg', ' deg')}", f"{100 * v:.1f} %")
             for k, v in m["recall"].items()]
    if m.get("recognition_precision_at_1") is not None:
        rows.append(("recognition precision@1", f"{100 * m['recognition_precision_at_1']:.1f} %"))
    rows.append(("map", f"{m['map']['landmarks']} landmarks, {m['map']['vrfs']} VRFs"))
    rows += map_point_rows(m["map"])
    rows.append(("map bytes", f"{m['map_bytes']:,}"))
    if m.get("hierarchical_map_bytes"):
        rows.append(("hierarchical map bytes (same images)",
                     f"{m['hierarchical_map_bytes']:,} ({100 * m['map_bytes'] / m['hierarchical_map_bytes']:.1f} %)"))
    rows.append(("median time per query", f"{m['timing_ms']['total']:.0f} ms"))
    if "training_s" in m:
        rows.append(("recognizer training", f"{m['training_s'] / 60:.1f} min"))
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in rows)
    return f"<table class='metrics'>{body}</table>"


def map_point_rows(counts: dict) -> list[tuple[str, str]]:
    """The point counts of METRICS.json's `map`, each named for what it counts (map_stats.json's words)."""
    rows = []
    if "points3d_kept" in counts:
        rows.append(("points kept (landmark-wise matching, in the VRFs)", f"{counts['points3d_kept']:,}"))
    if "points3d_stored" in counts:
        rows.append(("points stored (map.h5: the kept ones and the pruned ones the refinement uses)",
                     f"{counts['points3d_stored']:,}"))
    if "points3d_reconstructed" in counts:
        rows.append(("points reconstructed (the reference model)", f"{counts['points3d_reconstructed']:,}"))
    if "points3d" in counts and not rows:  # METRICS.json of an earlier version: the kept points
        rows.append(("points kept (landmark-wise matching, in the VRFs)", f"{counts['points3d']:,}"))
    return rows


def timing_chart(m: dict) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = m["timing_ms"]
    fig, ax = plt.subplots(figsize=(6.5, 2.2))
    left = 0.0
    colors = plt.cm.tab10(np.arange(len(STAGES)))
    for k, c in zip(STAGES, colors):
        ax.barh([0], [t.get(k, 0.0)], left=left, color=c, label=f"{k} {t.get(k, 0.0):.0f} ms")
        left += t.get(k, 0.0)
    ax.set_yticks([])
    ax.set_xlabel("median time per query (ms)")
    ax.legend(ncol=3, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.45), frameon=False)
    return _img(_png(fig), "time per stage")


def error_chart(errors: Sequence[tuple[float, float]]) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    dt = np.array([e[0] for e in errors if np.isfinite(e[0])]) * 100
    dr = np.array([e[1] for e in errors if np.isfinite(e[1])])
    fig, axes = plt.subplots(1, 2, figsize=(8, 2.6))
    for ax, v, name in ((axes[0], dt, "translation error (cm)"), (axes[1], dr, "rotation error (deg)")):
        if len(v):
            x = np.sort(v)
            ax.step(x, np.arange(1, len(x) + 1) / len(errors), where="post")
        ax.set_xlabel(name)
        ax.set_ylabel("share of queries")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].axvline(5, color="grey", ls="--", lw=0.8)
    axes[1].axvline(5, color="grey", ls="--", lw=0.8)
    fig.suptitle(f"cumulative error distribution ({len(errors) - len(dt)} of {len(errors)} not localized)",
                 fontsize=9)
    return _img(_png(fig), "error distribution")


def query_figures(loc, name: str, image: np.ndarray, result, ref_image: np.ndarray | None) -> str:
    """Query keypoints coloured by predicted landmark (outliers marked), and its landmark-wise matches
    against the VRF that gave the pose (inliers green, others red)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from .landmarks.viz import landmark_colors

    feats = result.features
    if feats is None or result.labels is None:
        return f"<p class='note'>{html.escape(name)}: {html.escape(result.reason or 'no keypoints')}</p>"
    labels = result.labels
    outlier = labels == 0
    colors = landmark_colors(loc.map.num_landmarks)
    fig, ax = plt.subplots(figsize=(5.2, 4))
    ax.imshow(image)
    k = feats.keypoints
    ax.scatter(k[outlier, 0], k[outlier, 1], s=6, marker="x", c="#888888", linewidths=0.6, label="rejected (label 0)")
    ax.scatter(k[~outlier, 0], k[~outlier, 1], s=7, c=colors[labels[~outlier] - 1], edgecolors="none")
    ax.set_title(f"{name}: {int((~outlier).sum())} keypoints kept, {int(outlier.sum())} rejected", fontsize=8)
    ax.axis("off")
    ax.legend(loc="lower right", fontsize=6)
    out = _img(_png(fig), f"{name} keypoints")
    if not result.success or result.landmark is None:
        return out + f"<p class='note'>not localized: {html.escape(result.reason)}</p>"
    label = int(result.landmark)
    view = loc.views[label]
    pairs = result.verification_matches
    in_view = {int(p): i for i, p in enumerate(view.point_ids)}
    q = feats.keypoints[pairs[:, 0]]
    r = view.features.keypoints[[in_view[int(p)] for p in pairs[:, 1]]].reshape(-1, 2)
    inl = np.asarray(result.verification_inliers, bool)
    h0, w0 = image.shape[:2]
    ref = ref_image if ref_image is not None else np.full((int(view.features.image_size[1]),
                                                           int(view.features.image_size[0]), 3), 40, np.uint8)
    h1, w1 = ref.shape[:2]
    canvas = np.zeros((max(h0, h1), w0 + w1, 3), np.uint8)
    canvas[:h0, :w0] = image
    canvas[:h1, w0:] = ref
    fig, ax = plt.subplots(figsize=(9, 3.6))
    ax.imshow(canvas)
    for ok, color in ((False, "#e03030"), (True, "#20c040")):
        s = inl == ok
        for a, b in zip(q[s][:300], r[s][:300]):
            ax.plot([a[0], b[0] + w0], [a[1], b[1]], color=color, lw=0.5, alpha=0.8)
    ax.set_title(f"landmark {label}: {int(inl.sum())} of {len(q)} matches are inliers of its pose "
                 f"(query left, its virtual reference frame right)", fontsize=8)
    ax.axis("off")
    return out + _img(_png(fig), f"{name} matches")


CSS = """
body { font-family: -apple-system, Segoe UI, Helvetica, Arial, sans-serif; margin: 24px auto; max-width: 1100px;
       color: #222; }
h1 { font-size: 24px; } h2 { font-size: 18px; margin-top: 28px; border-bottom: 1px solid #ddd; }
table.metrics { border-collapse: collapse; } table.metrics th { text-align: left; padding: 3px 14px 3px 0;
  font-weight: normal; color: #555; } table.metrics td { font-weight: 600; }
img { max-width: 100%; } .queries { display: flex; flex-wrap: wrap; gap: 12px; } .note { color: #a00; }
#landmarks3d { height: 560px; }
"""


def write_report(work: WorkDir, datasets: Sequence[PosedDataset], results: dict, metrics: dict, loc=None,
                 title: str = "pram localization report") -> Path:
    from .evaluation.metrics import pose_errors
    from .landmarks.viz import landmark_figure

    if loc is None:
        from .localization.localizer import Localizer
        loc = Localizer.from_work(work)
    gt = {ds.prefix + n: p for ds in datasets for n, p in ds.poses.items()}
    queries = [ds.prefix + q for ds in datasets for q in ds.queries]
    est = {n: r.pose for n, r in results.items() if r.success}
    errors = pose_errors(est, gt, queries)
    fig3d = landmark_figure(loc.map).to_html(include_plotlyjs=True, full_html=False, div_id="landmarks3d")

    # two queries: the best localized and the median one
    by_name = {ds.prefix + q: (ds, q) for ds in datasets for q in ds.queries}
    ok = sorted((n for n in queries if n in est), key=lambda n: errors[n][0])
    picks = [ok[0], ok[len(ok) // 2]] if len(ok) >= 2 else ok + [n for n in queries if n not in est][:2 - len(ok)]
    parts = []
    for n in dict.fromkeys(picks):
        ds, q = by_name[n]
        r = results[n]
        ref = None
        if r.success and loc.map.vrf_image_names:
            ref_name = loc.map.vrf_image_names[int(r.landmark) - 1]
            for d in datasets:
                if ref_name.startswith(d.prefix) and ref_name[len(d.prefix):] in d.mapping:
                    ref = d.read_image(ref_name[len(d.prefix):])
        err = errors[n]
        cap = (f"{html.escape(n)}: {100 * err[0]:.1f} cm, {err[1]:.2f} deg, {r.num_inliers} inliers"
               if r.success else f"{html.escape(n)}: not localized")
        parts.append(f"<div><h3>{cap}</h3>{query_figures(loc, n, ds.read_image(q), r, ref)}</div>")

    page = f"""<!DOCTYPE html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>{CSS}</style></head><body>
<h1>{html.escape(title)}</h1>
<p>{html.escape(', '.join(ds.name for ds in datasets))} &middot; features {html.escape(str(metrics.get('features')))}
&middot; {metrics['num_queries']} queries</p>
<h2>Results</h2>{metrics_table(metrics)}
<h2>Time per stage</h2>{timing_chart(metrics)}
<h2>Landmark map</h2><p>The points stored in the map ({loc.map.num_points:,}: the {loc.map.num_points_kept:,} kept
for landmark-wise matching and the pruned ones the refinement uses), coloured by landmark; each landmark's
virtual reference frame is drawn as a small camera. Drag to rotate.</p>{fig3d}
<h2>Queries</h2><div class="queries">{''.join(parts)}</div>
<h2>Error distribution</h2>{error_chart(list(errors.values()))}
</body></html>"""
    path = work.report
    with atomic_path(path) as tmp:
        tmp.write_text(page)
    logger.info("report written to %s", path)
    return path
