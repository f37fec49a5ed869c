"""`hrm diagnose` on a generator option outside the fitted library: a stiffening cable is
`unexplained`, on that cable (SPEC §7 `unexplained`)."""

from __future__ import annotations

import pytest
from test_diagnose import diagnose

from clients.diagnose import summary


@pytest.mark.slow
def test_a_cable_law_outside_the_library_is_unexplained_on_that_cable():
    rep = diagnose({"stiffening_cable": [1, 1e-4]})
    assert rep["unexplained"] is True
    where = rep["unexplained_location"]
    assert where["cable"] == 1 and where["text"]
    assert max(where["heldout_over_noise"].values()) > 2
    text = summary(rep)
    assert "UNEXPLAINED" in text and "Cable 1 carries" in text
    assert rep["rejected"]
