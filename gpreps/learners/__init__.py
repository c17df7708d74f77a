"""Learners of the upper-level policy (the :class:`gpreps.interfaces.Learner` protocol).

==================  ===================================================================
``reps.py``         contextual REPS (paper eq. 5; Table 1's update), its dual solver
``ccmaes.py``       contextual CMA-ES (Abdolmaleki et al. 2017)
``crkr.py``         cost-regularised kernel regression (Kober et al. 2010)
``pilco.py``        PILCO's policy update through its dynamics GP (Deisenroth & Rasmussen
                    2011; the GP is fitted by :class:`gpreps.sources.pilco.PilcoDynamics`)
==================  ===================================================================

Every learner's ``update(policy, contexts, omegas, returns, model=None)`` takes the sample
source's fitted model; only PILCO uses it.
"""
