"""Revisions of the solvers' numerics, apart from their code so that recording them is cheap.

A revision is bumped whenever a change alters results beyond round-off. Run folders record
them (:func:`aptrl.provenance.provenance`, ``solver_revisions``), so that a copied folder says
which numerics made it, and states cached from an earlier solver (FinRay-v0's periodic start)
are rebuilt.
"""

#: The fin-ray FSI solver (:mod:`aptrl.solvers.fsi`). 2: sub-steps at high CFL; 3: core to
#: 2 L downstream, far field growing by 40 % (125 x 124). (``FinRayConfig.substep_split =
#: "fractional"`` is an option of revision 3; its default, ``"whole"``, is what revision 3 did.)
FSI = 3
