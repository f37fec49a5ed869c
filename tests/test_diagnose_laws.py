"""`hrm diagnose` on the effects' own generator options: constant (Coulomb) cable friction
is friction, not a delay; a cable law outside the library is `unexplained` on that cable
(SPEC §7 `cable_friction` laws, `unexplained`)."""

from __future__ import annotations

import pytest
from test_diagnose import assert_modelled_to_noise, diagnose, params_of, within


@pytest.mark.slow
def test_constant_friction_is_friction_not_a_delay():
    rep = diagnose({"friction_force": 0.3}, tip_only=True, dt=0.1)
    names = [f["effect"] for f in rep["findings"]]
    assert rep["verdict"] == "cable_friction" and "time_delay" not in names
    par = params_of(rep, "cable_friction")
    assert par["law"] in ("constant", "both")
    assert within(par["friction_force"], 0.3)
    assert_modelled_to_noise(rep)


@pytest.mark.slow
def test_a_cable_law_outside_the_library_is_unexplained_on_that_cable():
    rep = diagnose({"stiffening_cable": [1, 1e-4]})
    assert rep["unexplained"] is True
    where = rep["unexplained_location"]
    assert where["cable"] == 1 and where["text"]
    assert rep["rejected"]
