#!/usr/bin/env bash
# Set up a bolero (github.com/rock-learning/bolero, DFKI) copy for the reference rows of
#   python -m gpreps.bench.contextual --bolero DEST --learners bolero-creps bolero-ccmaes
# bolero is only a reference to compare against, NOT a dependency of gpreps.
#
# usage: experiments/setup_bolero.sh SOURCE [DEST=outputs/bolero]  (DEST: default in this repo's
#        git-ignored outputs/)
#   SOURCE: a bolero source tree (copied), a git directory, bare or not (its HEAD is
#           exported), or a git URL such as https://github.com/rock-learning/bolero (cloned: the
#           one fetch not through pip, only if you pass one).
# Then: installs bolero.optimizer's deps (numpy, scipy, scikit-learn, pyyaml) and cython into
# .venv, pinned by constraints.txt; cythonises and compiles in place only
# bolero/utils/_ranking_svm.pyx, the one extension `import bolero.optimizer` needs (bolero's
# full `setup.py build_ext` fails in a plain venv); checks the import.
set -euo pipefail
src=${1:?usage: $0 SOURCE [DEST=outputs/bolero]}
repo=$(cd "$(dirname "$0")/.." && pwd)
dest=${2:-$repo/outputs/bolero}
py=$repo/.venv/bin/python
[ -e "$dest" ] && { echo "$dest exists; remove it or pick another DEST" >&2; exit 1; }

if [ -f "$src/bolero/__init__.py" ]; then
    mkdir -p "$dest" && cp -a "$src/." "$dest/"
elif [ -d "$src" ]; then
    mkdir -p "$dest" && git -C "$src" archive HEAD | tar -x -C "$dest"
else
    git clone --depth 1 "$src" "$dest"
fi

"$py" -m pip install -q -c "$repo/constraints.txt" numpy scipy scikit-learn pyyaml cython

cd "$dest"
"$py" - <<'EOF'
import numpy
from Cython.Build import cythonize
from setuptools import Extension, setup

ext = Extension("bolero.utils._ranking_svm", ["bolero/utils/_ranking_svm.pyx"],
                include_dirs=[numpy.get_include()], libraries=["m"], extra_compile_args=["-O3"])
setup(name="bolero-ranking-svm", script_args=["-q", "build_ext", "--inplace"],
      ext_modules=cythonize([ext], compiler_directives={"language_level": 3}, quiet=True))
EOF
PYTHONPATH="$dest" "$py" -c "from bolero.optimizer import CCMAESOptimizer, CREPSOptimizer"
echo "bolero ready: python -m gpreps.bench.contextual --bolero $dest --learners bolero-creps bolero-ccmaes"
