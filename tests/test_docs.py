"""The documents the code refers to exist in the repository, and the API reference builds."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# A reference is a path-like word ending in .md: "docs/formats.md", "README.md", "formats.md".
MD_REF = re.compile(r"(?<![\w/.-])((?:\.{1,2}/)?[\w.-]+(?:/[\w.-]+)*\.md)\b")
SEARCHED = ("mgmm_jax", "tests", "experiments", "notebooks", "docs")
SUFFIXES = {".py", ".md", ".sh", ".ipynb", ".toml", ".txt"}


def md_references(text: str) -> list[str]:
    """Every `*.md` path mentioned in `text` (URLs are left out)."""
    text = re.sub(r"https?://\S+", " ", text)
    return MD_REF.findall(text)


def resolves(ref: str, source: Path) -> bool:
    """A reference is good when it names a file from the repository root or from the folder
    of the file that mentions it. Paths into ../shared are outside the clone: never good."""
    if ref.startswith("../") and "shared" in ref:
        return False
    return (ROOT / ref).is_file() or (source.parent / ref).is_file()


def _files():
    yield ROOT / "README.md"
    for top in SEARCHED:
        for p in sorted((ROOT / top).rglob("*")):
            if p.is_file() and p.suffix in SUFFIXES and "__pycache__" not in p.parts:
                yield p


def test_reference_pattern():
    text = ("see docs/formats.md, performance.md and README.md; "
            "https://example.org/x.md is a URL; ../shared/docs/design.md is outside")
    assert md_references(text) == ["docs/formats.md", "performance.md", "README.md",
                                   "../shared/docs/design.md"]
    here = ROOT / "mgmm_jax" / "x.py"
    assert resolves("docs/formats.md", here)
    assert not resolves("formats.md", here)  # a bare name must be found beside its mention
    assert not resolves("docs/no-such-page.md", here)
    assert not resolves("../shared/docs/formats.md", here)


def test_every_md_reference_exists():
    broken = []
    for path in _files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        if path == Path(__file__).resolve():
            continue  # this file's own examples
        for ref in md_references(text):
            if not resolves(ref, path):
                broken.append(f"{path.relative_to(ROOT)}: {ref}")
    assert not broken, "references to missing documents:\n" + "\n".join(broken)


def test_formats_page_covers_the_contract():
    text = (ROOT / "docs" / "formats.md").read_text()
    for word in ("mgmm-scene/1", "mgmm-solution/1", '"polygon"', '"box"', '"circle"',
                 "bounds", "goal_reached_at", "stats.reason", "theta_1", "Memory bundle"):
        assert word in text, word
    from mgmm_jax.bench import COLUMNS

    missing = [c for c in COLUMNS if f"`{c}`" not in text]
    assert not missing, f"bench columns not documented in docs/formats.md: {missing}"


def test_api_reference_builds_without_warnings(tmp_path):
    if importlib.util.find_spec("pdoc") is None:
        pytest.skip("pdoc is not installed (pip install -e '.[dev]')")
    out = tmp_path / "api"
    run = subprocess.run([sys.executable, str(ROOT / "docs" / "build_api.py"), str(out)],
                         capture_output=True, text=True, cwd=ROOT, timeout=300, check=False)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "warning" not in run.stderr.lower(), run.stderr[-3000:]
    for page in ("index.html", "mgmm_jax.html", "mgmm_jax/world/scene.html",
                 "mgmm_jax/planners.html", "mgmm_jax/viz.html"):
        assert (out / page).is_file(), page
    assert "load_scene" in (out / "mgmm_jax/world/scene.html").read_text()
