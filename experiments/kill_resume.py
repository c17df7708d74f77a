"""Fault injection: SIGKILL a training run at random moments, resume it, compare.

    python experiments/kill_resume.py --kills 20 --workdir outputs/kill_resume

1. runs ``gpreps-train`` uninterrupted into ``<workdir>/reference``;
2. starts the same command into ``<workdir>/killed`` and SIGKILLs it at a random moment of work,
   ``--kills`` times in a row (each restart resumes from what is stored), then lets it finish;
3. checks: exactly the intended number of real episodes, every manifest checksum valid, no
   duplicate or missing index, the same contexts / omegas / rewards as the reference, and the
   same learning curve (metrics.csv). Prints one line per kill and a verdict; exit 1 on mismatch.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from gpreps.data import EpisodeStore, sha256_file


def command(run_dir: Path, overrides: list[str]) -> list[str]:
    return [
        sys.executable,
        "-m",
        "gpreps.cli",
        "task=cannon",
        "algorithm=reps",
        "seed=3",
        "trainer.progress=false",
        f"hydra.run.dir={run_dir}",
        *overrides,
    ]


def stored(run_dir: Path) -> int:
    return len(list((run_dir / "episodes").glob("[0-9]*.pt")))


def metrics(run_dir: Path) -> list[dict]:
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))

    # seconds of computation (update_s, fit_s, rollout_s, dual_s, ..., wall_s) differ between
    # runs; experience_s (seconds of real interaction) does not
    def kept(k: str) -> bool:
        return not k.endswith("_s") or k == "experience_s"

    return [{k: v for k, v in r.items() if kept(k)} for r in rows]


def check(reference: Path, killed: Path, expected: int) -> list[str]:
    problems = []
    entries = [
        json.loads(x) for x in (killed / "episodes" / "manifest.jsonl").read_text().splitlines()
    ]
    indices = [e["index"] for e in entries]
    if indices != list(range(expected)):
        problems.append(
            f"manifest indices {indices[:5]}... (len {len(indices)}) != 0..{expected - 1}"
        )
    for e in entries:
        if sha256_file(killed / "episodes" / e["file"]) != e["sha256"]:
            problems.append(f"checksum mismatch in {e['file']}")
    ref, got = EpisodeStore(reference / "episodes"), EpisodeStore(killed / "episodes")
    if len(got) != expected:
        problems.append(f"{len(got)} episodes stored, expected {expected}")
    for a, b in zip(ref, got):
        same = (
            torch.equal(a.context, b.context)
            and torch.equal(a.omega, b.omega)
            and a.reward == b.reward
        )
        if not same:
            problems.append(f"episode {a.index} differs from the uninterrupted run")
    if metrics(reference) != metrics(killed):
        problems.append("metrics.csv (learning curve) differs from the uninterrupted run")
    return problems


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--workdir", type=Path, default=Path("outputs/kill_resume"))
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0, help="seed of the kill times")
    p.add_argument("--max-growth", type=int, default=30, help="most new episodes before a kill")
    p.add_argument("--max-delay", type=float, default=0.3, help="most s after that")
    p.add_argument(
        "--max-overshoot",
        type=int,
        default=5,
        help="the delay ends early once this many more episodes are stored (a fast machine "
        "would otherwise finish the run within the delays)",
    )
    a = p.parse_args(argv)
    rng = random.Random(a.seed)
    expected = a.episodes
    overrides = [
        f"trainer.max_episodes={expected}",
        "algorithm.initial_episodes=10",
        "algorithm.episodes_per_update=5",
    ]
    a.workdir.mkdir(parents=True, exist_ok=True)
    reference, killed = a.workdir / "reference", a.workdir / "killed"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if not (reference / "metrics.csv").exists():
        subprocess.run(command(reference, overrides), check=True, env=env, capture_output=True)
    kills = 0
    while kills < a.kills:
        before = stored(killed)
        proc = subprocess.Popen(
            command(killed, overrides), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        # Kill at a random moment of real work, whatever the machine's speed: once the run has
        # stored a random number of new episodes, after a further random delay (mid-write,
        # mid-update or mid-checkpoint) that ends early where the run stores --max-overshoot
        # more, so that each kill costs at most max_growth + max_overshoot episodes.
        grow, delay = rng.randint(1, a.max_growth), rng.uniform(0.0, a.max_delay)
        try:
            while proc.poll() is None and stored(killed) < before + grow:
                time.sleep(0.005)
            end = time.monotonic() + delay
            cap = before + grow + a.max_overshoot
            while proc.poll() is None and time.monotonic() < end and stored(killed) < cap:
                time.sleep(0.002)
        except BaseException:
            proc.kill()
            raise
        if proc.poll() is not None:
            if proc.returncode != 0:
                print(proc.stderr.read().decode(), file=sys.stderr)
                print(f"run failed after a kill (exit {proc.returncode})")
                return 1
            print(f"the run finished before kill {kills + 1}: raise --episodes")
            return 2
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        kills += 1
        print(
            f"kill {kills:2d} after {grow:2d} new episodes + {delay:.3f} s: "
            f"{stored(killed)} episodes stored",
            flush=True,
        )
    t0 = time.time()
    done = subprocess.run(command(killed, overrides), env=env, capture_output=True, text=True)
    if done.returncode != 0:
        print(done.stderr, file=sys.stderr)
        print("the final resume failed")
        return 1
    problems = check(reference, killed, expected)
    quarantined = list((killed / "episodes" / "quarantine").glob("*")) + list(
        (killed / "quarantine").glob("*")
    )
    print(f"final resume took {time.time() - t0:.1f} s; {len(quarantined)} files set aside")
    if problems:
        print("FAIL: " + "; ".join(problems))
        return 1
    print(
        f"OK: {kills} SIGKILLs, {expected} episodes, checksums valid, no duplicates, "
        "same episodes and learning curve as the uninterrupted run"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
