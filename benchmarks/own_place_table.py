"""Table of `benchmarks/own_place.sh` results: SfM map (no poses) against the posed map.

    python benchmarks/own_place_table.py OUT_ROOT
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def _load(p: Path) -> dict | None:
    return json.loads(p.read_text()) if p.is_file() else None


def rows(root: Path) -> list[str]:
    out = [("| data | map | images registered | centre error after align (median / max) | "
            "recall (1 cm, 1°) | (2 cm, 2°) | (5 cm, 5°) | (25 cm, 2°) | median error | map time per image | matching pairs |"),
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for sfm in sorted(root.glob("*_sfm")):
        name = sfm.name[:-4]
        for kind, work, metrics_file in (("SfM (no poses)", sfm, "metrics_aligned.json"),
                                         ("posed (GT)", root / f"{name}_posed", "metrics.json")):
            summ, m = _load(work / "map_summary.json"), _load(work / metrics_file)
            if summ is None:
                continue
            scene = next(iter(summ["scenes"].values()))
            per_image = summ["timings_s"]["total"] / scene["images"]
            align = "-"
            if m and "alignment" in m:
                a = m["alignment"]
                align = f"{100 * a['median_centre_error']:.2f} / {100 * a['max_centre_error']:.2f} cm"
            rec = (f"{m['recall'].get('0.01m_1deg', float('nan')):.2f} | {m['recall'].get('0.02m_2deg', float('nan')):.2f}"
                   f" | {m['recall']['0.05m_5deg']:.2f}", f"{m['recall']['0.25m_2deg']:.2f}",
                   f"{100 * m['median_translation_m']:.2f} cm, {m['median_rotation_deg']:.2f}°") if m else ("- | - | -", "-", "-")
            out.append(f"| {name} | {kind} | {scene['images_registered']} / {scene['images']} | {align} | "
                       f"{rec[0]} | {rec[1]} | {rec[2]} | {per_image:.2f} s | {scene['pairs']} |")
    return out


if __name__ == "__main__":
    print("\n".join(rows(Path(sys.argv[1]))))
