"""The API reference builds from the docstrings (docs/build_api.py, pdoc) without warnings and
documents the public modules and names."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytest.importorskip("pdoc")

#: one page per public module (a package's page documents its __init__)
PAGES = ["index.html", "warp_softarm.html", "warp_softarm/model.html", "warp_softarm/physics.html",
         "warp_softarm/dynamics.html", "warp_softarm/statics.html", "warp_softarm/control.html",
         "warp_softarm/errors.html", "warp_softarm/figures.html", "studies.html", "studies/core.html",
         "studies/store.html", "studies/execution.html", "studies/reachability.html"]

#: public name -> the page that defines it (pdoc gives every documented member an anchor id)
NAMES = {
    "make_params": "warp_softarm/model/params.html",
    "solve_reach": "warp_softarm/statics/reach.html",
    "solve_grasp": "warp_softarm/statics/grasp.html",
    "simulate": "warp_softarm/dynamics/integrator.html",
    "DynamicObjective": "warp_softarm/control/adjoint.html",
    "optimize_control": "warp_softarm/control/optimize.html",
    "open_study": "studies/store.html",
}


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    out = tmp_path_factory.mktemp("api")
    proc = subprocess.run([sys.executable, str(ROOT / "docs" / "build_api.py"), str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr  # pdoc warnings are printed there
    return out


def test_every_public_module_has_a_page(api):
    missing = [page for page in PAGES if not (api / page).is_file()]
    assert not missing, missing


def test_key_public_names_are_documented_with_their_docstrings(api):
    for name, page in NAMES.items():
        text = (api / page).read_text()
        assert f'id="{name}"' in text, (name, page)
        # the member's entry carries a rendered docstring, not just its signature
        entry = text.split(f'id="{name}"', 1)[1].split('<section id="', 1)[0]
        assert 'class="docstring"' in entry, (name, page)


def test_the_top_page_names_the_curated_namespace(api):
    text = (api / "warp_softarm.html").read_text()
    for name in NAMES:
        if name != "open_study":
            assert name in text, name
    assert "open_study" in (api / "studies.html").read_text()
