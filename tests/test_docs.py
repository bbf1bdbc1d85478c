"""The documentation site builds with every link and page in place, and the README keeps
the two Quickstart lines where .ci/run and newcomers read them."""

from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
QUICKSTART = (
    "bash scripts/system_deps.sh && python3 -m venv .venv && . .venv/bin/activate && "
    "pip install -e . && python agent_mpo/run.py",
    "bash scripts/system_deps.sh && python3 -m venv .venv && . .venv/bin/activate && "
    "pip install -e '.[test]' && python -m pytest -q",
)


def test_mkdocs_builds_strictly(tmp_path):
    """`mkdocs build --strict` fails on a missing page, a broken link between pages or an
    API entry that names nothing."""
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert (tmp_path / "site" / "index.html").exists()
    assert (tmp_path / "site" / "api" / "index.html").read_text().count("VectorEnv") > 0


def test_the_readme_is_a_front_page_with_the_quickstart_and_links_into_the_docs():
    readme = (ROOT / "README.md").read_text()
    lines = readme.splitlines()
    for command in QUICKSTART:
        assert command in lines, command
    # The test command .ci/run runs is the README's second Quickstart line.
    assert QUICKSTART[1] in (ROOT / ".ci" / "run").read_text()
    pages = re.findall(r"\]\(docs/([a-z_]+\.md)\)", readme)
    assert len(set(pages)) >= 6, pages
    for page in pages:
        assert (ROOT / "docs" / page).exists(), page
    assert len(readme.split()) < 1200, "the front page is read in two minutes"


def python_blocks(page: str) -> list[str]:
    blocks, current = [], None
    for line in (ROOT / "docs" / page).read_text().splitlines():
        if current is None and line.strip() == "```python":
            current = []
        elif current is not None and line.strip() == "```":
            blocks.append("\n".join(current))
            current = None
        elif current is not None:
            current.append(line)
    return blocks


def test_the_suite_pages_examples_run(tmp_path):
    """Every Python example on the suite's page runs as written (a newcomer's first code)."""
    blocks = python_blocks("suite.md")
    assert len(blocks) >= 4
    for k, block in enumerate(blocks):
        script = tmp_path / f"example_{k}.py"
        script.write_text(block)
        result = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                                text=True, timeout=300,
                                env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")})
        assert result.returncode == 0, f"example {k}:\n{block}\n{result.stderr[-3000:]}"
