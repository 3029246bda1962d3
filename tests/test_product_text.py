"""The product speaks of itself only: no work-log history or machine paths in tracked files.

Every tracked text file (code, help texts, specs, docs, README, results) is read line by line.
A line fails when it names a work session ("session 12", "sessions 23-24"), an issue number
("issue 17", "issue #17", "(issues 18, 19)"), an absolute path of the machine that wrote it
("/work/...", "/root/...", "/tmp/...", "/home/...") or the unshipped "SPEC" file instead of
``docs/spec.md``. Where history matters, the text gives a date or a commit instead.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: What a line must not contain, each with the reason the failure message gives.
PATTERNS: dict[str, re.Pattern[str]] = {
    "a work-session number (give a date or a commit)": re.compile(
        r"\bsessions?[ -]\d", re.IGNORECASE
    ),
    "an issue number (describe the work instead)": re.compile(r"\bissues?[ -]?#?\d", re.IGNORECASE),
    "an absolute machine path (use a path relative to the repository)": re.compile(
        r"(?:^|[\s\"'(=`:,\[])/(?:work|root|tmp|home)/"
    ),
    # An upper-case SPEC used as a name, not as an identifier (SPEC = ..., SPEC.format,
    # _STATE_SPEC, SPEC_DIR): the file it names does not ship, docs/spec.md does.
    "a citation of SPEC (link docs/spec.md's section instead)": re.compile(
        r"\bSPEC\b(?!\s*[=.(\[_])"
    ),
}

#: Files whose content is not text a reader sees.
BINARY_SUFFIXES = {".safetensors", ".png", ".gif", ".jpg", ".jpeg", ".pdf", ".npz", ".pt"}


def findings(line: str) -> list[str]:
    """The reasons ``line`` fails, empty when it is clean."""
    return [why for why, pattern in PATTERNS.items() if pattern.search(line)]


def tracked_text_files() -> list[Path]:
    """Tracked files that are text, this test excluded (it spells the patterns out)."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, text=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: no list of tracked files")
    paths = []
    for name in filter(None, out.split("\0")):
        path = ROOT / name
        if path.suffix in BINARY_SUFFIXES or path.resolve() == Path(__file__).resolve():
            continue
        if path.is_file():
            paths.append(path)
    return paths


@pytest.mark.parametrize(
    "line",
    [
        "measured in session 12",
        "Session 30 (2026-12-18)",
        "sessions 23-24, 3 seeds each",
        "its session-29 run moved",
        "#the-local-head-session-21",
        "issue 17's goals",
        "see issue #17",
        "(issues 18, 19)",
        "Issue-17 deliverable",
        "run_dir: /work/main/results/x",
        '"run_dir": "/tmp/probe/akl001_s1"',
        "PYTHONPATH=/tmp/oldwt python",
        "cd /root/turret && make",
        "`/home/user/runs`",
        "fixed in the project's SPEC",
        "SPEC §3's network",
        "(SPEC deviation)",
    ],
)
def test_matcher_flags_history_and_machine_paths(line: str) -> None:
    assert findings(line), line


@pytest.mark.parametrize(
    "line",
    [
        "measured on 2026-12-18 at commit 50824e5",
        "a training session of 2M steps",  # "session" without a number
        "the issue's goals",
        "tissue 3",  # a word that only ends in "issue"
        "results/work/tmp/file.csv",  # relative paths
        "runs/tmp/x and ./home/y",
        "see docs/spec.md §3",
        "https://example.org/home/index.html",
        "SPEC = '''",  # identifiers in code
        "SPEC.format(target=target)",
        "_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION",
        "SPEC_DIR / name",
    ],
)
def test_matcher_passes_clean_text(line: str) -> None:
    assert findings(line) == [], line


def test_tracked_files_hold_no_history_or_machine_paths() -> None:
    failures = []
    for path in tracked_text_files():
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue  # a binary format without a known suffix
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            continue
        for number, line in enumerate(text.splitlines(), start=1):
            for why in findings(line):
                failures.append(f"{path.relative_to(ROOT)}:{number}: {why}: {line.strip()[:120]}")
    assert not failures, f"{len(failures)} lines name history or machine paths:\n" + "\n".join(
        failures
    )
