"""The runtime: everything one control tick needs, in one package.

``robot`` (kinematics), ``virtual_fixtures`` (the constraint rows of every fixture kind and the
fixture-set file), ``qp`` and ``solver`` (the per-tick quadratic program), ``control`` (the
readable Python controller, the reference and test oracle) and ``tick`` (the same tick compiled
into one numba call). ``ctfix.sim`` and ``ctfix.service`` drive it.
"""
