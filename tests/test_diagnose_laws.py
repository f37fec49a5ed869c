"""`hrm diagnose` on a generator option outside the fitted library: a stiffening cable is
found by the dictionary and modelled as a discovered term on that cable (SPEC §7
`discovered`), and the fit falls to the noise."""

from __future__ import annotations

import pytest
from test_diagnose import P, diagnose, within
from test_discovered import assert_explained_to_noise, terms_of

from clients.diagnose import summary

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system


@pytest.mark.slow
def test_a_cable_law_outside_the_library_becomes_a_discovered_stiffening():
    """Cable 1's tension grows as k·u·(1 + u/u0) once stretched: a stiffening of k/u0 N/m²."""
    rep = diagnose({"stiffening_cable": [1, 1e-4]})
    assert rep["verdict"] == "discovered"
    term = terms_of(rep)["cable_1_stiffening"]
    assert term["cable"] == 1 and within(term["coefficient"], P.k / 1e-4)
    assert abs(term["coefficient"]) > 3 * term["coefficient_std"]
    assert not {"cable_stiffness", "gravity", "pretension"} & {f["effect"] for f in rep["findings"]}
    assert_explained_to_noise(rep)
    assert "cable 1 stiffening" in summary(rep)
