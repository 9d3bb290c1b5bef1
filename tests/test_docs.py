"""The documentation builds: ``mkdocs build --strict`` (broken links, missing pages or API
references, any warning fail it), and the README keeps what CI and a new user rely on."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_mkdocs_build_strict(tmp_path):
    pytest.importorskip("mkdocs", reason="the docs extra (pip install -e '.[docs]')")
    site = tmp_path / "site"
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                           str(site)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    for page in ("index.html", "start/index.html", "guide/daemon/index.html",
                 "results/index.html", "reference/configuration/index.html",
                 "reference/api/index.html"):
        assert (site / page).is_file(), page
    config = (site / "reference" / "configuration" / "index.html").read_text()
    for key in ("max_pace", "hysteresis_soc", "slow_branch", "current_sign", "BMS_VCAN_MODE"):
        assert key in config, key
    assert "bms_node.estimation.estimator.Estimator" in (
        site / "reference" / "api" / "index.html").read_text()
    assert not (ROOT / "docs" / PAGE_NOT_WRITTEN).exists()  # generated in the build only


PAGE_NOT_WRITTEN = Path("reference") / "configuration.md"


def test_every_figure_the_results_page_shows_exists():
    text = (ROOT / "docs" / "results.md").read_text()
    figures = [line.split("(", 1)[1].split(")", 1)[0] for line in text.splitlines()
               if line.startswith("![")]
    assert figures, "results.md shows no figure"
    for name in figures:
        assert (ROOT / "docs" / name).is_file(), name


def test_the_readme_is_short_and_has_the_two_commands():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    assert "bms-node demo --time-scale 10 --duration 60" in text
    assert "tools/run-tests" in text  # .ci/run runs the README's test command


def _shell_blocks(path: Path) -> list[str]:
    """The lines of the ``sh`` code blocks of a Markdown file, comments and prompts off."""
    lines, inside = [], False
    for line in path.read_text().splitlines():
        if line.strip().startswith("```"):
            inside = not inside and line.strip() in ("```sh", "```bash")
            continue
        if inside:
            lines.append(line.split(" #", 1)[0].removeprefix("$ ").strip())
    return lines


def shown_commands() -> set[tuple[str, ...]]:
    """Every program the docs' and the README's shell blocks run, as the argv that asks it
    for its help: bms-node subcommands, bms-sim, ``python -m`` modules, benchmark scripts."""
    found: set[tuple[str, ...]] = set()
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    for line in (line for page in pages for line in _shell_blocks(page)):
        words = line.replace("(", " ").replace(")", " ").replace("$", " ").split()
        for k, word in enumerate(words):
            nxt = words[k + 1] if k + 1 < len(words) else ""
            if word.endswith("bin/bms-node") or word == "bms-node":
                found.add(("bms-node", nxt) if nxt and not nxt.startswith("-") else ("bms-node",))
            elif word == "bms-sim":
                found.add(("bms-sim",))
            elif word == "-m" and k and words[k - 1].startswith("python") and nxt != "pytest":
                found.add(("python", "-m", nxt))
            elif word.startswith("benchmarks/") and word.endswith(".py"):
                found.add(("python", word))
    return found


def test_every_command_the_docs_show_exists():
    commands = shown_commands()
    assert ("bms-node", "demo") in commands and ("bms-node", "run") in commands
    bin_dir = Path(sys.executable).parent
    for argv in sorted(commands):
        if argv[0] == "python":
            cmd = [sys.executable, *argv[1:]]
        else:
            cmd = [str(bin_dir / argv[0]), *argv[1:]]
        done = subprocess.run([*cmd, "--help"], cwd=ROOT, capture_output=True, text=True,
                              timeout=120)
        assert done.returncode == 0 and "usage" in done.stdout.lower(), (argv, done.stderr)
    for tool in {w for page in [ROOT / "README.md", *(ROOT / "docs").rglob("*.md")]
                 for line in _shell_blocks(page) for w in line.split()
                 if w.startswith("tools/")}:
        assert (ROOT / tool).is_file(), tool
