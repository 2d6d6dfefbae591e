"""Every fast command of the README runs as pasted, in order, against a tiny copy of the data.

The README is read when the test runs (it is rewritten often). Its ```bash blocks are split into
commands (comments dropped, ``\\`` continuations joined) and its ```python blocks are run whole.

Which commands run (the rule, also stated in the README's "Test" section):

- skipped: set-up and test runners (``pip install``, ``venv``, ``pytest``, ``.ci/run``);
- skipped: anything that loads the language model or runs for minutes — ``intent train``,
  ``intent calibrate``, ``bench intent``, ``bench corpus``, ``report``, ``corpus gallery``, ``--replays 10``,
  ``--model lm``, a
  ``replay`` or ``intent eval`` without ``--model heuristic`` / ``--model classical`` (they default to
  the LM), and ``perceive`` / ``bench perception`` without ``--max-frames``;
- skipped: a command that names the ``--out`` folder of a skipped command (it needs its output);
- everything else runs, in README order, with the working directory a fresh folder beside a
  ``shared/data`` that holds a few files of each source (so ``../shared/data`` resolves as in the
  README), and must exit 0.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: The README under test; INTENTGATE_README points the test at a draft instead.
README = Path(os.environ.get("INTENTGATE_README", REPO / "README.md"))

#: A few files of every source (the same subset as the corpus tests), plus the clip and the weights.
DATA_FILES: tuple[str, ...] = (
    "scenarionet/nuscenes-mini", "scenarionet/waymo",
    "commonroad/ngsim/USA_US101-11_1_T-1.xml", "commonroad/ngsim/USA_Lanker-2_4_T-1.xml",
    "kitti-tracking/label/0004.txt", "kitti-tracking/oxts/0004.txt", "kitti-tracking/calib/0004.txt",
    "av2/forecasting", "video", "weights",
)
SETUP = ("pip install", "python3 -m venv", "pytest", ".ci/run")
SLOW = ("intent train", "intent calibrate", "bench intent", "bench corpus", "--replays 10", "--model lm",
        "intentgate report", "corpus gallery")
HEURISTIC = ("--model heuristic", "--model classical")


def blocks(text: str) -> list[tuple[str, str]]:
    """(language, body) of every fenced code block."""
    return [(m.group(1), m.group(2)) for m in re.finditer(r"^```(\w*)\n(.*?)^```", text, re.S | re.M)]


def commands(body: str) -> list[str]:
    """Shell commands of a bash block: comments dropped, continuation lines joined."""
    out, cur = [], ""
    for line in body.splitlines():
        s = line.split(" #", 1)[0].rstrip() if not line.lstrip().startswith("#") else ""
        if not s.strip() and not cur:
            continue
        if s.endswith("\\"):
            cur += s[:-1] + " "
            continue
        out.append((cur + s).strip())
        cur = ""
    return [c for c in out if c]


def skip_reason(cmd: str, skipped_outs: set[str]) -> str | None:
    """Why ``cmd`` is not run by this test (None: it runs)."""
    if any(k in cmd for k in SETUP):
        return "set-up / test runner"
    if any(k in cmd for k in SLOW):
        return "slow (LM or minutes)"
    if re.search(r"intentgate (replay|intent eval)\b", cmd) and not any(k in cmd for k in HEURISTIC):
        return "defaults to the LM"
    if re.search(r"intentgate (perceive|bench perception)\b", cmd) and "--max-frames" not in cmd:
        return "whole clip (minutes on a loaded 2-core machine)"
    for out in skipped_outs:
        if out and out in cmd:
            return f"needs {out} from a skipped command"
    return None


def _out_dir(cmd: str) -> str | None:
    try:
        toks = shlex.split(cmd)
    except ValueError:
        return None
    for i, t in enumerate(toks[:-1]):
        if t == "--out":
            return toks[i + 1].rstrip("/")
    return None


def test_commands_parse_and_brackets_are_gone() -> None:
    text = README.read_text(encoding="utf-8")
    cmds = [c for lang, body in blocks(text) if lang == "bash" for c in commands(body)]
    assert cmds, "README has no bash blocks"
    for c in cmds:
        shlex.split(c)  # pastes into a shell: quotes balanced
        assert not re.search(r"\[--?[a-z]", c), f"optional-argument brackets do not paste: {c}"
        assert "LOCAL_MODEL_DIR" not in c and "NAME" not in c.split("#")[0], f"placeholder in: {c}"


def test_doc_commands_run(shared_data: Path, tmp_path: Path) -> None:
    text = README.read_text(encoding="utf-8")
    root = tmp_path / "shared" / "data"
    for rel in DATA_FILES:
        src = shared_data / rel
        if not src.exists():
            pytest.skip(f"{src} not in the shared data")
        dst = root / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            # copied, not linked: the readers do not follow a folder symlinked out of the data root
            # (`rglob`, and the trust rule of docs/trust.md), so a linked source would silently give nothing
            shutil.copytree(src, dst)
        else:
            shutil.copy(src, dst)
    work = tmp_path / "repo"
    work.mkdir()
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"), MPLBACKEND="Agg")
    exe = shlex.quote(sys.executable)
    ran, skipped_outs, log = 0, set(), []
    for lang, body in blocks(text):
        if lang == "python":
            if "create_model(\"lm\")" in body.replace("'", '"'):
                continue
            r = subprocess.run([sys.executable, "-c", body], cwd=work, env=env, capture_output=True, text=True,
                               timeout=600)
            assert r.returncode == 0, f"README python block failed:\n{body}\n{r.stderr[-2000:]}"
            ran += 1
            continue
        if lang != "bash":
            continue
        for cmd in commands(body):
            why = skip_reason(cmd, skipped_outs)
            if why:
                if (o := _out_dir(cmd)) is not None:
                    skipped_outs.add(o)
                log.append(f"skip ({why}): {cmd}")
                continue
            run = re.sub(r"\.venv/bin/(intentgate|python)\b",
                         lambda m: f"{exe} -m intentgate.cli" if m.group(1) == "intentgate" else exe, cmd)
            r = subprocess.run(["bash", "-c", run], cwd=work, env=env, capture_output=True, text=True, timeout=900)
            assert r.returncode == 0, f"README command failed (rc {r.returncode}): {cmd}\n{r.stderr[-3000:]}"
            log.append(f"ran: {cmd}")
            ran += 1
    assert ran >= 3, "\n".join(log)


#: The README is a product page (issue 28): at most this many lines; the lab notebook lives in docs/.
MAX_README_LINES = 200
_LINK = re.compile(r"\]\(([^)\s]+)\)")


def _anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _broken_links(page: Path, base: Path | None = None) -> list[str]:
    """Relative links of ``page`` (resolved from ``base``, default its folder) whose file, or ``#anchor`` in a
    Markdown file, does not exist."""
    base = page.parent if base is None else base
    bad = []
    for target in _LINK.findall(page.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+:", target):
            continue  # absolute URLs are not checked here
        path, _, anchor = target.partition("#")
        dest = (base / path).resolve() if path else page
        if not dest.exists():
            bad.append(target)
        elif anchor and dest.suffix == ".md":
            heads = re.findall(r"^#+ (.+)$", dest.read_text(encoding="utf-8"), re.M)
            if anchor not in {_anchor(h) for h in heads}:
                bad.append(target)
    return bad


def test_readme_is_short_and_its_doc_links_exist() -> None:
    text = README.read_text(encoding="utf-8")
    n = len(text.splitlines())
    assert n <= MAX_README_LINES, f"README has {n} lines (at most {MAX_README_LINES}; move detail to docs/)"
    named = set(re.findall(r"\bdocs/[\w./-]+\.md\b", text))
    assert {"docs/results.md", "docs/models.md", "docs/evaluation.md"} <= named, sorted(named)
    missing = sorted(d for d in named if not (REPO / d).is_file())
    assert not missing, f"README names docs that do not exist: {missing}"
    assert not _broken_links(README, REPO), _broken_links(README, REPO)


@pytest.mark.parametrize("page", sorted((REPO / "docs").glob("*.md")), ids=lambda p: p.name)
def test_docs_links_resolve(page: Path) -> None:
    assert not _broken_links(page), f"{page.name}: broken links {_broken_links(page)}"


def test_ci_runs_the_readme_set_up_and_test_commands() -> None:
    """`.ci/run` installs with the README's one set-up command (quiet flags aside) and runs its test command."""
    text = (REPO / "README.md").read_text()
    cmds = [c for lang, body in blocks(text) if lang == "bash" for c in commands(body)]
    setup = [c for c in cmds if c.startswith("python3 -m venv")]
    tests = [c for c in cmds if c.startswith(".venv/bin/python -m pytest -m")]
    assert len(setup) == 1 and tests, "the README names one set-up command and a test command"
    ci = [ln.strip() for ln in (REPO / ".ci" / "run").read_text().splitlines()]
    assert setup[0] in [ln.replace(" -q ", " ") for ln in ci]
    assert tests[0] in ci
