"""Run folders record the solvers' revisions (which numerics made a result)."""

from aptrl.provenance import provenance
from aptrl.solvers import revisions
from aptrl.solvers.fsi import REVISION


def test_the_revision_is_recorded_with_every_result():
    assert REVISION == revisions.FSI == 3
    assert provenance()["solver_revisions"] == {"fsi": 3}
