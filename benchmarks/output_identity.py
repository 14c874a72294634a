"""Digest of every artefact the pipeline writes on two small phantoms, to prove a refactor changes no output.

Runs the CLI as a user does (``phantom``, ``reconstruct``, ``measure``, ``calibrate``, ``annotate``,
``landmark``, ``evaluate``) with fixed seeds and writes one SHA-256 per artefact. Binary artefacts (PLY,
NPY, PNG, COLMAP, TUM) are hashed as bytes; JSON is hashed after dropping the keys that hold wall-clock
times or the folder the run was made in, which differ between any two runs. Compare two digests with
``--compare A.json B.json``: it lists every artefact that differs, is missing or is new, and exits 1 if any.

    python benchmarks/output_identity.py --work /tmp/identity --json before.json
    # ... change the code ...
    python benchmarks/output_identity.py --work /tmp/identity --json after.json
    python benchmarks/output_identity.py --compare before.json after.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

#: Keys whose values are timings, dates, hosts or absolute paths: they differ between two identical runs.
VOLATILE_KEYS = {
    "seconds", "elapsed_s", "wall_s", "time_s", "started", "finished", "created", "timestamp", "date",
    "duration_s", "host", "hostname", "pid", "python", "platform", "versions", "version", "path", "run",
    "root", "out", "gt_dir", "input", "source", "started_at", "finished_at", "updated", "updated_at",
    # Stage digests and file times: they follow the input files' paths and mtimes (the configs they hash are compared).
    "digest", "lineage", "mtime_ns",
}

#: Two phantoms: the demo's motion with plain tissue, and a turning motion with fine texture and
#: similar tissue colours (so the texture and the colour options' code paths are covered).
SCENES = {
    "common": ["--motion", "common", "--frames", "40", "--width", "192", "--height", "160", "--seed", "0"],
    "pivot-fine": ["--motion", "pivot", "--frames", "40", "--width", "192", "--height", "160", "--seed", "1",
                   "--texture", "fine", "--tissue-colours", "similar"],
}
TRAIN = ["--iterations", "120", "--checkpoint-every", "60", "--train-seed", "0"]


def _cli(*args: str, answers: dict[str, str] | None = None, work: Path | None = None) -> str:
    """Run ``arthrosplat ARGS``; with ``answers``, a refusal is an answer too: the exit status, stdout and
    stderr are digested under the command's name instead of stopping the run."""
    result = subprocess.run([sys.executable, "-m", "arthrosplat", "-q", *args], capture_output=True, text=True)
    if answers is not None:
        out, err = (_unrooted(text, work) if work else text for text in (result.stdout, result.stderr))
        said = f"{result.returncode}\n{_scrub_text(out)}\n{_scrub_text(err)}"
        answers[f"cli/{len(answers):02d}-{args[0]}"] = hashlib.sha256(said.encode()).hexdigest()
    elif result.returncode != 0:
        raise SystemExit(f"arthrosplat {' '.join(args)} failed ({result.returncode}):\n{result.stderr}")
    return result.stdout


def _scrub(value: Any, key: str = "") -> Any:
    if isinstance(value, dict):
        if key == "outputs":  # a stage record's digests of its files: a JSON output's holds its timings
            value = {k: v for k, v in value.items() if not k.endswith(".json")}
        if key == "inputs" and all(isinstance(v, str) for v in value.values()):  # upstream stage digests
            return {}
        return {k: _scrub(v, k) for k, v in sorted(value.items()) if not _volatile(k)}
    if isinstance(value, list):
        return [_scrub(v) for v in value]
    return value


def _volatile(key: str) -> bool:
    return (
        key in VOLATILE_KEYS
        or key.startswith(("seconds", "timings"))
        or key.endswith(("_seconds", "_time", "_s_per_step", "_ms", "_fps", "_cpu_s", "per_second", "per_cpu_second"))
    )


def _scrub_text(text: str) -> str:
    """A command's output without what differs between two identical runs: JSON is scrubbed like a file;
    log lines lose their clock time; lines that report seconds are dropped."""
    try:
        return json.dumps(_scrub(json.loads(text)), sort_keys=True)
    except ValueError:
        pass
    lines = [re.sub(r"^\d\d:\d\d:\d\d ", "", line) for line in text.splitlines()]
    return "\n".join(line for line in lines if not re.search(r"second|\d s\b", line))


def digest_file(path: Path, work: Path) -> str:
    """SHA-256 of ``path``: its bytes, or for JSON and Markdown its scrubbed content (key-sorted), with the
    work folder's path written as ``WORK`` so that two work folders compare equal."""
    if path.suffix == ".md":
        return hashlib.sha256(_scrub_text(_unrooted(path.read_text(), work)).encode()).hexdigest()
    if path.suffix == ".json":
        try:
            content = json.loads(_unrooted(path.read_text(), work))
        except (ValueError, UnicodeDecodeError):
            return hashlib.sha256(path.read_bytes()).hexdigest()
        return hashlib.sha256(json.dumps(_scrub(content), sort_keys=True).encode()).hexdigest()
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _skipped(rel: str) -> bool:
    # Checkpoints are training's scratch (removed at the end); logs and videos carry times or encoder state.
    return "/checkpoints/" in f"/{rel}" or rel.endswith((".log", ".lock", ".mp4", ".html"))


def _unrooted(text: str, work: Path) -> str:
    return text.replace(str(work.resolve()), "WORK").replace(str(work), "WORK")


def digest_tree(root: Path, work: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): digest_file(p, work) for p in sorted(root.rglob("*"))
            if p.is_file() and not _skipped(str(p.relative_to(root)))}


def run_scene(work: Path, name: str, phantom_args: list[str]) -> dict[str, str]:
    phantom = work / f"{name}-phantom"
    run = work / f"{name}-run"
    shutil.rmtree(run, ignore_errors=True)
    if not (phantom / "camera.json").exists():
        _cli("phantom", *phantom_args, str(phantom))
    _cli("reconstruct", str(phantom / "frames"), "--camera", str(phantom / "camera.json"), "--out", str(run),
         *TRAIN)
    said: dict[str, str] = {}

    def ask(*args: str) -> None:
        _cli(*args, answers=said, work=work)

    ask("calibrate", str(run), "--frame", "10", "--from", "60.5,80.5", "--to", "130.5,80.5", "--length-mm", "7")
    ask("measure", str(run), "--frame", "10", "--from", "60.5,80.5", "--to", "130.5,90.5")
    ask("measure", str(run), "--frame", "20", "--from", "30.5,40.5", "--to", "160.5,120.5")
    ask("annotate", str(run), "--frame", "0", "--mask", str(_structure_mask(phantom, "acl", work / f"{name}-acl.png")),
         "--name", "acl", "--no-video")
    ask("annotate", str(run), "--frame", "5", "--box", "40,40,120,110", "--name", "box", "--no-video")
    ask("annotate", str(run), "--frame", "8", "--points", "96,80,100,84", "--name", "pts", "--no-video")
    ask("landmark", str(run), "--frame", "12", "--at", "96.5,80.5", "--name", "tip", "--json")
    ask("evaluate", str(run), "--gt", str(phantom / "gt"), "--pairs", "60", "--skip-baseline")
    return {**digest_tree(run, work), **said}


def _structure_mask(phantom: Path, structure: str, out: Path) -> Path:
    """The ground-truth mask (255 inside) of ``structure`` on the phantom's first frame, as a PNG."""
    import cv2

    names = json.loads((phantom / "gt" / "labels.json").read_text())
    ids = [int(k) for k, v in names.items() if v == structure] if isinstance(names, dict) else []
    labels = cv2.imread(str(phantom / "gt" / "labels" / "000000.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(out), ((labels == ids[0]) * 255).astype("uint8") if ids else labels * 0)
    return out


def compare(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    lines = []
    for scene in sorted(set(a["scenes"]) | set(b["scenes"])):
        da, db = a["scenes"].get(scene, {}), b["scenes"].get(scene, {})
        for rel in sorted(set(da) | set(db)):
            if rel not in da:
                lines.append(f"{scene}: new      {rel}")
            elif rel not in db:
                lines.append(f"{scene}: missing  {rel}")
            elif da[rel] != db[rel]:
                lines.append(f"{scene}: differs  {rel}")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("bench-out/identity"))
    parser.add_argument("--json", type=Path, help="write the digest here")
    parser.add_argument("--scenes", default=",".join(SCENES), help="comma-separated subset of " + ",".join(SCENES))
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"), help="compare two digests instead")
    args = parser.parse_args()
    if args.compare:
        a, b = (json.loads(p.read_text()) for p in args.compare)
        lines = compare(a, b)
        print("\n".join(lines) if lines else f"identical: {sum(len(s) for s in a['scenes'].values())} artefacts")
        return 1 if lines else 0
    args.work.mkdir(parents=True, exist_ok=True)
    scenes = {name: run_scene(args.work, name, SCENES[name]) for name in args.scenes.split(",")}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    result = {"commit": commit, "scenes": scenes}
    text = json.dumps(result, indent=1, sort_keys=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    print(f"{sum(len(s) for s in scenes.values())} artefacts digested ({commit})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
