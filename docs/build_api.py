"""Build the API reference (HTML pages from the docstrings) with pdoc.

    python docs/build_api.py [OUT]      # default build/api; open OUT/index.html

Documents ``warp_softarm`` with all its submodules and ``studies`` with its modules (``studies``
lists only its re-exported names in ``__all__``, so its modules are named here explicitly).
Exits 1 if pdoc warns (a docstring or annotation it cannot render), printing the warnings.
"""

from __future__ import annotations

import pkgutil
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def modules() -> list[str]:
    """The module names pdoc is given: both packages, and the studies' modules one by one."""
    import studies

    return ["warp_softarm", "studies", *sorted(f"studies.{m.name}" for m in pkgutil.iter_modules(studies.__path__))]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else ROOT / "build" / "api"
    sys.path.insert(0, str(ROOT))  # the checkout, also when it is not installed
    import pdoc
    import pdoc.render

    from warp_softarm import __version__
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    pdoc.render.configure(docformat="restructuredtext", footer_text=f"warp_softarm {__version__}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pdoc.pdoc(*modules(), output_directory=out)
    # only pdoc's own warnings count: imported libraries' deprecation notices are not the docs' fault
    ours = [w for w in caught if "pdoc" in Path(w.filename).parts]
    for w in ours:
        print(f"pdoc warning: {w.message}", file=sys.stderr)
    print(f"API reference: {out / 'index.html'}")
    return 1 if ours else 0


if __name__ == "__main__":
    sys.exit(main())
