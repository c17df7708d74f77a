"""Learners of the upper-level policy (the :class:`gpreps.interfaces.Learner` protocol).

==================  ===================================================================
``reps.py``         contextual REPS (paper eq. 5; Table 1's update), its dual solver
``ccmaes.py``       contextual CMA-ES (Abdolmaleki et al. 2017)
``crkr.py``         cost-regularised kernel regression (Kober et al. 2010)
==================  ===================================================================
"""
