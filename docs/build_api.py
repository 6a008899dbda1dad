"""Build the HTML API reference of mgmm_jax with pdoc: `python docs/build_api.py [OUT]`.

pdoc's own command line follows a package's `__all__` when it looks for submodules, and
`mgmm_jax.__all__` lists functions, not modules, so `python -m pdoc mgmm_jax` documents
almost nothing. This script hands pdoc every module of the package (found with `pkgutil`,
`__main__` and private modules left out). Any warning pdoc raises while building is an error
(exit 1), so a docstring or import that pdoc cannot handle is caught by the tests.
"""

from __future__ import annotations

import argparse
import pkgutil
import sys
import warnings
from pathlib import Path


def module_names() -> list[str]:
    """Every public module of mgmm_jax, the package itself first."""
    import mgmm_jax

    names = ["mgmm_jax"]
    for info in pkgutil.walk_packages(mgmm_jax.__path__, "mgmm_jax."):
        parts = info.name.split(".")
        if any(p.startswith("_") for p in parts):
            continue
        names.append(info.name)
    return names


def build(out: Path) -> list[str]:
    """Write the reference into `out`; returns the documented module names."""
    import pdoc.doc
    import pdoc.render

    pdoc.render.configure(docformat="google", search=True, show_source=True)
    names = module_names()
    modules = {name: pdoc.doc.Module.from_name(name) for name in names}
    for name, module in modules.items():
        page = out / f"{name.replace('.', '/')}.html"
        page.parent.mkdir(parents=True, exist_ok=True)
        page.write_text(pdoc.render.html_module(module, modules), encoding="utf-8")
    (out / "index.html").write_text(pdoc.render.html_index(modules), encoding="utf-8")
    (out / "search.js").write_text(pdoc.render.search_index(modules), encoding="utf-8")
    return names


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python docs/build_api.py", description=__doc__.split("\n")[0])
    ap.add_argument("out", nargs="?", default="build/api", help="output folder (default build/api)")
    args = ap.parse_args(argv)
    try:
        import pdoc  # noqa: F401
    except ImportError:
        print("error: pdoc is not installed (pip install -e '.[dev]')", file=sys.stderr)
        return 2
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        names = build(Path(args.out))
    for w in caught:
        print(f"warning: {w.filename}:{w.lineno}: {w.message}", file=sys.stderr)
    if caught:
        return 1
    print(f"documented {len(names)} modules in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
