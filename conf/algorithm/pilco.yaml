# PILCO (Deisenroth & Rasmussen 2011): moment-matching predictions through an exact SE-ARD GP and
# the analytic gradient of the expected cost, L-BFGS (gpreps/learners/pilco.py; the dynamics GP:
# gpreps/sources/pilco.py). Single context: task=pendulum. The paper's setting: 6 s of random
# experience first.
learner:
  _target_: gpreps.learners.pilco.PILCO
  iterations: 50           # L-BFGS iterations per update
  exploration_std: 0.001   # the controller is deterministic after the first update
  keep_if_disputed: 10.0   # c: keep the last controller where its real episode cost < c and the refit model predicts > that + c
                           # (null: never; 10: no relapse after the first balance on 5 seeds, docs/results/table2_pendulum.md)
source:
  _target_: gpreps.sources.pilco.PilcoDynamics
  max_points: 100          # transitions in the GP at most (subset of data: O(E^2 N^2) per step)
  iterations: 100          # L-BFGS iterations of the evidence
  max_snr: 500.0           # soft bound on each output's sf / sn (the PILCO reference code's curb); null: none (the
                           # noise-free transitions then drive it to 3e3-1e4 and the moment matching to round-off)
  subset: random           # which transitions when there are more: random (uniform over all) | recent
                           # (recent: the random-policy data fell out of the GP and PILCO oscillated)
                           # | last_and_random (the last episode's, at most half, and uniform over the rest)
initial_episodes: 15       # ~6 s of random experience: a random controller falls within 0.42 s (mean of 40)
episodes_per_update: 1
max_episodes: 40       # default budget of real episodes (trainer.max_episodes)
