"""Bad inputs and faults against a tiny WORK: how each ended, and whether the WORK's finished files are
byte-identical afterwards (issue 15).

    python benchmarks/faults.py [--root /tmp/pram-faults] [--out docs/faults.md]

Builds a tiny scene (16 mapping images, 3 queries, 320x240, generated) and its WORK (`pram run`, SIFT,
30 training steps), then runs every case as a real `python -m pram ...` process. Each case ends as:
clear error (exit 1, one `pram: error:` line), usage error (exit 2), handled (the right result, checked),
internal error (exit 3), traceback, native dump, or data changed (a finished file of a WORK differs, or a
file appeared outside the folders given). Prints a markdown table; --out also writes it with the
command, machine and date.
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "benchmarks") not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import machine  # noqa: E402
FINISHED = ("map.h5", "recognizer.pt", "recognizer_last.pt", "features.h5", "matches.h5", "datasets.json",
            "sfm/images.bin", "sfm/points3D.bin", "sfm/cameras.bin")
CASE_TIMEOUT_S = 300
PROGRESS = re.compile(r"\d+%\||\d+/\d+ \[|\?\w+/s\]")  # a tqdm bar


def digests(work: Path) -> dict[str, str]:
    return {n: hashlib.sha256((work / n).read_bytes()).hexdigest() for n in FINISHED if (work / n).is_file()}


def pram(*argv, timeout: float = CASE_TIMEOUT_S, term_after: float | None = None, sig=signal.SIGTERM,
         stdout_closed: bool = False, term_when: Callable[[], bool] | None = None) -> tuple[int, str]:
    """Run `python -m pram ARGV`; with term_after / term_when, send `sig` after that many seconds / once
    term_when() holds (polled for at most a minute)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.Popen([sys.executable, "-m", "pram", *map(str, argv)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=env)
    if stdout_closed:
        p.stdout.close()
    if term_when is not None:
        t0 = time.monotonic()
        while p.poll() is None and not term_when() and time.monotonic() - t0 < 60:
            time.sleep(0.05)
        if p.poll() is None:
            p.send_signal(sig)
    if term_after is not None:
        try:
            p.wait(timeout=term_after)
        except subprocess.TimeoutExpired:
            p.send_signal(sig)
    try:
        err = p.communicate(timeout=timeout)[1] if not stdout_closed else p.stderr.read()
        p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        return -9, "timeout"
    err = err.decode(errors="replace")
    lines = [ln for ln in err.replace("\r", "\n").splitlines()
             if ln.strip() and not PROGRESS.search(ln) and not ln.startswith("WARNING")]
    return p.returncode, "\n".join(lines)


@dataclass
class Case:
    group: str
    name: str
    run: Callable[["Bench"], tuple[int, str]]
    handled: Callable[["Bench", int, str], bool] | None = None  # None: an error is the right end
    work: str = "main"  # which WORK's finished files must stay identical ("main" or "copy")


class Bench:
    def __init__(self, root: Path):
        self.root = root
        self.scene = root / "scene"
        self.work = root / "W"
        self.scratch = root / "scratch"

    def build(self) -> None:
        sys.path.insert(0, str(ROOT / "src"))
        from pram.demo.scene import generate_scene
        if not (self.work / "recognizer.pt").is_file():
            shutil.rmtree(self.root, ignore_errors=True)
            generate_scene(self.scene, seed=3, num_mapping=16, num_queries=3, width=320, height=240)
            code, err = pram("run", self.scene, "--out", self.work, "--features", "sift", "--max-steps", "30",
                             timeout=900)
            if code != 0:
                sys.exit(f"building the tiny WORK failed: {err}")

    def fresh(self, name: str) -> Path:
        d = self.scratch / name
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir(parents=True)
        return d

    def dataset(self, name: str, change: Callable[[Path], None]) -> Path:
        """A copy of the scene (images linked) changed by `change`."""
        d = self.fresh(name) / "ds"
        shutil.copytree(self.scene, d, ignore=shutil.ignore_patterns("images"))
        (d / "images").mkdir()
        for f in (self.scene / "images").iterdir():
            shutil.copy2(f, d / "images" / f.name)
        change(d)
        return d

    def work_copy(self, name: str) -> Path:
        d = self.fresh(name) / "W"
        shutil.copytree(self.work, d)
        self.copy = d
        self.copy_digests = digests(d)
        return d


def _edit(path: Path, fn: Callable[[list[str]], list[str]]) -> None:
    path.write_text("\n".join(fn(path.read_text().splitlines())) + "\n")


def _first_image_line(lines: list[str]) -> int:
    return next(i for i, ln in enumerate(lines) if ln.strip() and not ln.startswith("#"))


def _set_fields(d: Path, fields: dict[int, str], file="images.txt") -> None:
    def fn(lines):
        i = _first_image_line(lines)
        p = lines[i].split()
        for k, v in fields.items():
            p[k] = v
        lines[i] = " ".join(p)
        return lines
    _edit(d / "gt" / file, fn)


def _mapping(d: Path) -> list[str]:
    return (d / "mapping.txt").read_text().split()


def _queries_list(b: Bench, name: str, fn: Callable[[list[str]], list[str]]) -> Path:
    q = b.fresh(name) / "q.txt"
    q.write_text("\n".join(fn((b.scene / "queries_with_intrinsics.txt").read_text().splitlines())) + "\n")
    return q


def _replace_first(lines: list[str], i: int, value: str) -> list[str]:
    p = lines[0].split()
    p[i] = value
    lines[0] = " ".join(p)
    return lines


def map_of(b: Bench, name: str, change: Callable[[Path], None], *extra) -> tuple[int, str]:
    ds = b.dataset(name, change)
    return pram("map", ds, "--out", ds.parent / "W", "--features", "sift", *extra)


def cases() -> list[Case]:
    import cv2
    import numpy as np
    C: list[Case] = []

    def add(group, name, run, handled=None, work="main"):
        C.append(Case(group, name, run, handled, work))

    # --- dataset names
    add("names", "mapping name ../../../escape/images/x.png",
        lambda b: map_of(b, "n1", lambda d: _edit(d / "mapping.txt", lambda l: l + ["../../../escape/images/x.png"])))
    add("names", "absolute mapping name",
        lambda b: map_of(b, "n2", lambda d: _edit(d / "mapping.txt", lambda l: l + [str(d / "images" / l[0])])))
    add("names", "mapping name with a space",
        lambda b: map_of(b, "n3", lambda d: (shutil.copy(d / "images" / _mapping(d)[0], d / "images" / "a b.png"),
                                              _edit(d / "mapping.txt", lambda l: l + ["a b.png"]))))
    add("names", "image name with a space in gt/images.txt",
        lambda b: map_of(b, "n4", lambda d: _set_fields(d, {9: "a b.png"})))
    add("names", "empty mapping.txt", lambda b: map_of(b, "n5", lambda d: (d / "mapping.txt").write_text("")))
    add("names", "duplicate mapping name",
        lambda b: map_of(b, "n6", lambda d: _edit(d / "mapping.txt", lambda l: l + [l[0]])))
    add("names", "query name ../x.png in the query list",
        lambda b: pram("localize", b.work, "--queries", _queries_list(b, "n7", lambda l: _replace_first(l, 0, "../x.png")),
                       "--images", b.scene / "images", "--out", b.scratch / "n7" / "p.txt"))
    add("names", "absolute query name",
        lambda b: pram("localize", b.work, "--queries",
                       _queries_list(b, "n8", lambda l: _replace_first(l, 0, str(b.scene / "images" / l[0].split()[0]))),
                       "--images", b.scene / "images", "--out", b.scratch / "n8" / "p.txt"))
    # --- cameras
    add("cameras", "zero focal in gt/cameras.txt", lambda b: map_of(b, "c1", lambda d: _set_fields(d, {4: "0"}, "cameras.txt")))
    add("cameras", "negative focal in gt/cameras.txt",
        lambda b: map_of(b, "c2", lambda d: _set_fields(d, {4: "-300"}, "cameras.txt")))
    add("cameras", "NaN principal point in gt/cameras.txt",
        lambda b: map_of(b, "c3", lambda d: _set_fields(d, {6: "nan"}, "cameras.txt")))
    add("cameras", "zero width camera", lambda b: map_of(b, "c4", lambda d: _set_fields(d, {2: "0"}, "cameras.txt")))
    add("cameras", "unknown camera model", lambda b: map_of(b, "c5", lambda d: _set_fields(d, {1: "FOO"}, "cameras.txt")))
    add("cameras", "query with negative focal",
        lambda b: pram("localize", b.work, "--queries", _queries_list(b, "c6", lambda l: _replace_first(l, 4, "-300")),
                       "--images", b.scene / "images", "--out", b.scratch / "c6" / "p.txt"))
    add("cameras", "query with zero focal",
        lambda b: pram("localize", b.work, "--queries", _queries_list(b, "c7", lambda l: _replace_first(l, 4, "0")),
                       "--images", b.scene / "images", "--out", b.scratch / "c7" / "p.txt"))
    add("cameras", "query intrinsics for another image size",
        lambda b: pram("localize", b.work, "--queries", _queries_list(b, "c8", lambda l: _replace_first(l, 2, "640")),
                       "--images", b.scene / "images", "--out", b.scratch / "c8" / "p.txt"))
    # --- poses and gt
    add("poses", "NaN quaternion in gt", lambda b: map_of(b, "p1", lambda d: _set_fields(d, {1: "nan"})))
    add("poses", "zero quaternion in gt",
        lambda b: map_of(b, "p2", lambda d: _set_fields(d, {1: "0", 2: "0", 3: "0", 4: "0"})))
    add("poses", "infinite translation in gt", lambda b: map_of(b, "p3", lambda d: _set_fields(d, {6: "inf"})))
    add("poses", "mapping image without a pose",
        lambda b: map_of(b, "p4", lambda d: _edit(d / "gt" / "images.txt",
                                                  lambda l: [x for x in l if _mapping(d)[1] not in x])))

    def no_empty_lines(b):
        gt = b.fresh("p5") / "gt"
        shutil.copytree(b.scene / "gt", gt)
        _edit(gt / "images.txt", lambda l: [x for x in l if x.strip()])
        a = pram("evaluate", b.work / "poses.txt", "--gt", b.scene / "gt", "--queries", b.scene / "queries.txt",
                 "--json", gt.parent / "a.json")
        c = pram("evaluate", b.work / "poses.txt", "--gt", gt, "--queries", b.scene / "queries.txt",
                 "--json", gt.parent / "b.json")
        return (c[0] or a[0]), c[1]
    add("poses", "gt/images.txt without the empty POINTS2D lines (evaluate)", no_empty_lines,
        lambda b, code, err: code == 0 and json.loads((b.scratch / "p5" / "a.json").read_text())
        == json.loads((b.scratch / "p5" / "b.json").read_text()))
    # --- images
    add("images", "mapping image twice the size of its camera",
        lambda b: map_of(b, "i1", lambda d: cv2.imwrite(str(d / "images" / _mapping(d)[0]), cv2.resize(
            cv2.imread(str(d / "images" / _mapping(d)[0])), (640, 480)))))
    add("images", "corrupt mapping image",
        lambda b: map_of(b, "i2", lambda d: (d / "images" / _mapping(d)[0]).write_bytes(b"\x89PNG broken")))
    add("images", "missing mapping image", lambda b: map_of(b, "i3", lambda d: (d / "images" / _mapping(d)[0]).unlink()))
    add("images", "every mapping image constant colour",
        lambda b: map_of(b, "i4", lambda d: [cv2.imwrite(str(d / "images" / n), np.full((240, 320, 3), 90, np.uint8))
                                             for n in _mapping(d)]))
    add("images", "every query image missing",
        lambda b: pram("localize", b.work, "--queries", b.scene / "queries_with_intrinsics.txt",
                       "--images", b.fresh("i5"), "--out", b.scratch / "i5" / "p.txt"))
    # --- outputs
    loc = ("localize", "--queries", "--images")

    def localize_to(out_fn):
        return lambda b: pram("localize", b.work, "--queries", b.scene / "queries_with_intrinsics.txt",
                              "--images", b.scene / "images", "--out", out_fn(b))
    del loc
    add("outputs", "localize --out WORK/map.h5", localize_to(lambda b: b.work / "map.h5"))
    add("outputs", "localize --out WORK/recognizer.pt", localize_to(lambda b: b.work / "recognizer.pt"))
    add("outputs", "localize --out the query list", localize_to(lambda b: b.scene / "queries_with_intrinsics.txt"))
    add("outputs", "localize --out an existing folder", localize_to(lambda b: b.fresh("o4")))
    add("outputs", "localize --out below a file", localize_to(lambda b: b.scene / "mapping.txt" / "p.txt"))
    add("outputs", "evaluate --json onto the pose file",
        lambda b: pram("evaluate", b.work / "poses.txt", "--gt", b.scene / "gt", "--queries", b.scene / "queries.txt",
                       "--json", b.work / "poses.txt"))
    # --- finished artefacts
    add("finished", "map D --out FINISHED_WORK", lambda b: pram("map", b.scene, "--out", b.work))
    add("finished", "map D --out FINISHED_WORK --features sift",
        lambda b: pram("map", b.scene, "--out", b.work, "--features", "sift"))
    add("finished", "baseline D --out FINISHED_WORK --features xfeat (the WORK is SIFT)",
        lambda b: pram("baseline", b.scene, "--out", b.work, "--features", "xfeat"))
    add("finished", "run D --out FINISHED_WORK", lambda b: pram("run", b.scene, "--out", b.work, "--max-steps", "1"))

    def train_fresh(b):
        w = b.work_copy("f4")
        (w / "recognizer_last.pt").unlink()
        del b.copy_digests["recognizer_last.pt"]
        return pram("train", w, "--max-minutes", "0")
    add("finished", "train --max-minutes 0 without recognizer_last.pt", train_fresh,
        lambda b, code, err: code == 0 and digests(b.copy)["recognizer.pt"] == b.copy_digests["recognizer.pt"],
        work="copy")
    add("finished", "train --preset paper --max-minutes 0.05 on a trained WORK",
        lambda b: pram("train", b.work_copy("f5"), "--preset", "paper", "--max-minutes", "0.05"), work="copy")

    def train_worse_paper_force(b):
        w = b.work_copy("f6")
        r = pram("train", w, "--preset", "paper", "--max-steps", "2", "--force")
        b.copy_digests = {k: v for k, v in b.copy_digests.items() if not k.startswith("recognizer")}
        return r
    add("finished", "train --preset paper --force: old recognizer kept as .prev", train_worse_paper_force,
        lambda b, code, err: code == 0 and (b.copy / "recognizer.pt.prev").is_file()
        and (b.copy / "recognizer_last.pt.prev").is_file()
        and hashlib.sha256((b.copy / "recognizer.pt.prev").read_bytes()).hexdigest()
        == digests(b.work)["recognizer.pt"], work="copy")
    # --- evaluate
    add("evaluate", "NaN in the GT of a query",
        lambda b: pram("evaluate", b.work / "poses.txt", "--gt", _gt_with(b, "e1", {6: "nan"}),
                       "--queries", b.scene / "queries.txt"))

    def dup_lines(b):
        p = b.fresh("e2") / "p.txt"
        gt = [ln for ln in (b.scene / "gt" / "images.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        q = (b.scene / "queries.txt").read_text().split()[0]
        line = next(ln for ln in gt if ln.split()[-1] == q).split()
        p.write_text(f"{q} {' '.join(line[1:8])}\n" * 2)
        return pram("evaluate", p, "--gt", b.scene / "gt", "--queries", b.scene / "queries.txt")
    add("evaluate", "duplicate pose lines", dup_lines)

    def json_inf(b):
        p = b.fresh("e3") / "p.txt"
        p.write_text("")
        return pram("evaluate", p, "--gt", b.scene / "gt", "--queries", b.scene / "queries.txt", "--json", p.parent / "m.json")
    add("evaluate", "--json with unlocalized queries (infinite errors)", json_inf,
        lambda b, code, err: code == 0 and json.loads((b.scratch / "e3" / "m.json").read_text(),
                                                      parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
        ["median_translation_m"] is None)
    add("evaluate", "closed stdout pipe (| head)",
        lambda b: pram("evaluate", b.work / "poses.txt", "--gt", b.scene / "gt", "--queries", b.scene / "queries.txt",
                       "--json", b.fresh("e4") / "m.json", stdout_closed=True),
        lambda b, code, err: code == 141 and (b.scratch / "e4" / "m.json").is_file() and not err)
    # --- usage
    add("usage", "--dataset-preset foo", lambda b: pram("map", b.scene, "--out", b.fresh("u1") / "W", "--dataset-preset", "foo"))
    add("usage", "--max-minutes nan", lambda b: pram("train", b.work, "--max-minutes", "nan"))
    add("usage", "--max-minutes -1", lambda b: pram("train", b.work, "--max-minutes", "-1"))
    add("usage", "--max-steps -1", lambda b: pram("train", b.work, "--max-steps", "-1"))
    add("usage", "--landmarks many", lambda b: pram("map", b.scene, "--out", b.fresh("u5") / "W", "--landmarks", "many"))
    add("usage", "localize a folder that is not a WORK",
        lambda b: pram("localize", b.fresh("u6"), "--queries", b.scene / "queries_with_intrinsics.txt",
                       "--images", b.scene / "images", "--out", b.scratch / "u6" / "p.txt"))
    add("usage", "train a folder that is not a WORK", lambda b: pram("train", b.fresh("u7")))

    def corrupt_map(b):
        w = b.work_copy("u8")
        (w / "map.h5").write_bytes(b"not a map")
        b.copy_digests["map.h5"] = digests(w)["map.h5"]
        return pram("localize", w, "--queries", b.scene / "queries_with_intrinsics.txt", "--images", b.scene / "images",
                    "--out", w.parent / "p.txt")
    add("usage", "localize with a corrupt map.h5", corrupt_map, work="copy")
    # --- signals
    add("signals", "SIGTERM during pram train",
        lambda b: pram("train", b.work_copy("s1"), "--max-steps", "100000", term_after=15),
        lambda b, code, err: code == 143 and err.strip() == "pram: terminated", work="copy")
    add("signals", "SIGINT during pram train",
        lambda b: pram("train", b.work_copy("s2"), "--max-steps", "100000", term_after=15, sig=signal.SIGINT),
        lambda b, code, err: code == 130 and err.strip() == "pram: interrupted", work="copy")

    def term_map(b):
        out = b.fresh("s3") / "W"
        r = pram("map", b.scene, "--out", out, "--features", "sift",
                 term_when=lambda: (out / "features.partial.h5").is_file())  # during extraction
        b.s3 = pram("map", b.scene, "--out", out, "--features", "sift", "--force")  # resumes its extraction
        return r
    add("signals", "SIGTERM during extraction in pram map, then map again", term_map,
        lambda b, code, err: code in (0, 143) and "Traceback" not in err and b.s3[0] == 0)
    return C


def _gt_with(b: Bench, name: str, fields: dict[int, str]) -> Path:
    gt = b.fresh(name) / "gt"
    shutil.copytree(b.scene / "gt", gt)
    q = (b.scene / "queries.txt").read_text().split()[0]

    def fn(lines):
        for i, ln in enumerate(lines):
            if ln.strip() and not ln.startswith("#") and ln.split()[-1] == q:
                p = ln.split()
                for k, v in fields.items():
                    p[k] = v
                lines[i] = " ".join(p)
        return lines
    _edit(gt / "images.txt", fn)
    return gt


def outcome(case: Case, b: Bench, code: int, err: str) -> str:
    if code == -9:
        return "timeout"
    if "Traceback" in err:
        return "traceback"
    if "*** " in err or "SIGTERM" in err or "Check failed" in err or code < 0:
        return "native dump / killed"
    if code == 3 or "internal error" in err:
        return "internal error"
    if case.handled is not None:
        return "handled" if case.handled(b, code, err) else f"wrong result (exit {code})"
    if code == 1 and err.startswith("pram: error:") and err.count("\n") == 0:
        return "clear error"
    if code == 2 and "usage:" in err:
        return "usage error"
    if code == 0:
        return "accepted (should fail)"
    return f"exit {code}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default="/tmp/pram-faults")
    ap.add_argument("--out", default=None, help="also write the table (markdown) here")
    ap.add_argument("-k", default=None, help="only cases whose name contains this")
    args = ap.parse_args()
    b = Bench(Path(args.root))
    b.build()
    base = digests(b.work)
    rows = []
    t_all = time.perf_counter()
    for case in cases():
        if args.k and args.k not in case.name:
            continue
        t0 = time.perf_counter()
        code, err = case.run(b)
        end = outcome(case, b, code, err)
        changed = digests(b.work) != base
        if case.work == "copy":  # the files the case must keep (new ones may appear)
            now = digests(b.copy)
            changed = changed or any(now.get(k) != v for k, v in b.copy_digests.items())
        escaped = any(True for _ in b.root.rglob("escape")) or Path("/tmp/escape").exists() or Path("/escape").exists()
        if changed or escaped:
            end = "data changed" if changed else "outside the folders"
        first = err.splitlines()[-1] if err else ""
        rows.append((case.group, case.name, code, end, first[:150], time.perf_counter() - t0))
        print(f"{case.group:9} {case.name:60} exit {code:>4}  {end:14} {first[:100]}", flush=True)
    lines = ["| class | input / fault | exit | ended as | message (last line of stderr) |", "|---|---|---|---|---|"]
    for g, n, code, end, msg, _ in rows:
        msg = msg.replace("|", "\\|").replace(str(b.root), "ROOT")
        lines.append(f"| {g} | {n} | {code} | {end} | {msg} |")
    ends = {}
    for r in rows:
        ends[r[3]] = ends.get(r[3], 0) + 1
    summary = ", ".join(f"{v} {k}" for k, v in sorted(ends.items(), key=lambda kv: -kv[1]))
    identical = digests(b.work) == base
    table = "\n".join(lines)
    print()
    print(table)
    print(f"\n{len(rows)} cases: {summary}; the tiny WORK's finished files byte-identical afterwards: {identical} "
          f"({time.perf_counter() - t_all:.0f} s)")
    if args.out:
        text = (f"Command: `python benchmarks/faults.py --out {args.out}`; machine: {machine()}; "
                f"date: {datetime.date.today()}.\n\n"
                f"{table}\n\n{len(rows)} cases: {summary}. The tiny WORK's finished files ({', '.join(FINISHED)}) "
                f"byte-identical afterwards: {identical}.\n")
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
