# Behaviour baseline of the structure refactor: the same seeds must give the same metrics.csv after it.
# usage: same_seeds.sh REPO OUTDIR   (GPREPS_TRAIN: the gpreps-train to run, default the one on PATH;
#        PYTHONPATH=REPO makes it run REPO's code)
cd $1; export PYTHONPATH=$1
T=${GPREPS_TRAIN:-gpreps-train}
C="trainer.num_threads=1 trainer.progress=false logger=none seed=3"
for a in gpreps gp_direct reps reps_extra_context crkr ccmaes gpreps_ccmaes; do
  n=30; case $a in reps|reps_extra_context|crkr|ccmaes) n=300;; esac
  $T task=cannon algorithm=$a trainer.max_episodes=$n $C hydra.run.dir=$2/cannon_$a > $2/cannon_$a.log 2>&1
done
$T task=throwing algorithm=gpreps trainer.max_episodes=12 $C hydra.run.dir=$2/throwing_gpreps > $2/throwing_gpreps.log 2>&1
$T task=throwing algorithm=reps trainer.max_episodes=200 $C hydra.run.dir=$2/throwing_reps > $2/throwing_reps.log 2>&1
echo BASELINE DONE
