#!/usr/bin/env bash
# The runs behind docs/results.md, in the order they ran (2 CPU cores, one after the other).
# Usage: bash docs/results/run.sh RUNS   then   python docs/results/collect.py RUNS
# Every run resumes: rerunning skips the rows already in RUNS/<group>/<pane>/results.db, and a
# larger --seeds adds seeds to a pane without recomputing the ones it has.
set -euo pipefail
RUNS=${1:?usage: run.sh RUNS_DIR}
HERE=$(cd "$(dirname "$0")" && pwd)

# 1. The quick variants of all twelve panes, GalilAI and the PNN (2 seeds each, reduced searches).
quick() { galilai bench run "$1-quick" --out "$RUNS/quick/$1-quick" --workers 2; }
for pane in hopper-gravity_x-mass hopper-gravity-mass hopper-mass-friction \
            walker2d-gravity_x-mass walker2d-gravity-mass walker2d-mass-friction \
            halfcheetah-gravity_x-mass halfcheetah-gravity-mass halfcheetah-mass-friction; do
  quick "$pane"
done

# 2. The paper's full protocol (20 x 20 plan search, full grids) for the three Hopper panes,
#    GalilAI, seed 0 first; more seeds are added at the end while time allows.
full() { galilai bench run "$1" --out "$RUNS/full/$1" --detector galilai --seeds "$2" --workers 2; }
for pane in hopper-gravity_x-mass hopper-gravity-mass hopper-mass-friction; do full "$pane" 1; done

# 3. The TriFinger quick panes (after a fix that lets their workers start processes).
for pane in trifinger-perception_frequency-block_mass trifinger-damping-block_mass trifinger-block_mass-block_size; do
  quick "$pane"
done

# 4. Full protocol on sub-grids, where a full grid costs too much on two cores: the PNN on the
#    Hopper horizontal-gravity pane, GalilAI on the TriFinger perception pane (the two overlapped).
galilai bench run "$HERE/sweeps/hopper-gravity_x-mass-pnn-subgrid.toml" \
  --out "$RUNS/full/hopper-gravity_x-mass-pnn-subgrid" --workers 1
galilai bench run "$HERE/sweeps/trifinger-perception_frequency-block_mass-subgrid.toml" \
  --out "$RUNS/full/trifinger-perception_frequency-block_mass-subgrid" --workers 1

# 5. Not run yet: more seeds for the Hopper panes (the paper used 10: `full PANE 10`).
for pane in hopper-gravity_x-mass hopper-gravity-mass hopper-mass-friction; do full "$pane" 10; done

# 6. Release 0.2: the calibrated verdict (the default, 19 probes per seed from the harness) beside
#    the paper's (`galilai-paper`), on the nine MuJoCo quick panes and the three full Hopper panes
#    (seed 0). New seeding scheme, so these rows are not the rows above re-run bit for bit.
verdicts_quick() { galilai bench run "$1-quick" --out "$RUNS/verdicts/$1-quick" --detector galilai --detector galilai-paper --workers 2; }
for pane in hopper-gravity_x-mass hopper-gravity-mass hopper-mass-friction \
            walker2d-gravity_x-mass walker2d-gravity-mass walker2d-mass-friction \
            halfcheetah-gravity_x-mass halfcheetah-gravity-mass halfcheetah-mass-friction; do
  verdicts_quick "$pane"
done
for pane in hopper-gravity_x-mass hopper-gravity-mass hopper-mass-friction; do
  galilai bench run "$pane" --out "$RUNS/verdicts/$pane" --detector galilai --detector galilai-paper --seeds 1 --workers 2
done
galilai bench run "$HERE/sweeps/trifinger-perception_frequency-block_mass-3x3.toml" \
  --out "$RUNS/verdicts/trifinger-perception_frequency-block_mass-3x3" --workers 2
for pane in trifinger-perception_frequency-block_mass trifinger-damping-block_mass trifinger-block_mass-block_size; do
  verdicts_quick "$pane"
done
# 7. The three TriFinger quick panes on the MuJoCo engine, both verdicts (1 worker).
for pane in trifinger-mujoco-perception_frequency-block_mass trifinger-mujoco-damping-block_mass trifinger-mujoco-block_mass-block_size; do
  galilai bench run "$pane-quick" --out "$RUNS/verdicts/$pane-quick" --detector galilai --detector galilai-paper --workers 1
done
galilai bench run "$HERE/sweeps/trifinger-mujoco-perception_frequency-block_mass-3x3.toml" \
  --out "$RUNS/verdicts/trifinger-mujoco-perception_frequency-block_mass-3x3" --workers 1
# collect with: python docs/results/collect.py RUNS --groups verdicts

# 8. Release 0.3, the paper's seed count. (a) GalilAI's default fit (`fit = "distribution"`: 17
#    outcome-placed training values, its own 158 probes, the conditional guarantee) on the MuJoCo
#    panes, 10 seeds, gravity panes first (the sweeps in docs/results/sweeps/default/; see
#    docs/results.md for which finished). (b) The shipped sweeps' `galilai` entry (the default
#    statistic on the pane's own training values, 19 shared probes, marginal guarantee), 10 seeds,
#    and the TriFinger panes on both engines at the seeds stated on the results page.
for pane in hopper-gravity-mass walker2d-gravity-mass halfcheetah-gravity-mass \
            hopper-gravity_x-mass walker2d-gravity_x-mass halfcheetah-gravity_x-mass \
            hopper-mass-friction walker2d-mass-friction halfcheetah-mass-friction; do
  galilai bench run "$HERE/sweeps/default/$pane-default.toml" --out "$RUNS/default/$pane-default" --workers 2
done
for pane in hopper-gravity-mass hopper-gravity_x-mass hopper-mass-friction \
            walker2d-gravity-mass walker2d-gravity_x-mass walker2d-mass-friction; do
  galilai bench run "$pane" --out "$RUNS/panes10/$pane" --detector galilai --workers 2
done
galilai bench run trifinger-mujoco-block_mass-block_size --out "$RUNS/panes10/trifinger-mujoco-block_mass-block_size" \
  --detector galilai --seeds 5 --workers 1
galilai bench run trifinger-mujoco-perception_frequency-block_mass \
  --out "$RUNS/panes10/trifinger-mujoco-perception_frequency-block_mass" --detector galilai --seeds 2 --workers 1
galilai bench run trifinger-block_mass-block_size --out "$RUNS/panes10/trifinger-block_mass-block_size" \
  --detector galilai --seeds 2 --workers 1
# collect with: python docs/results/collect.py RUNS --groups default panes10

# 9. The current default (25 outcome-placed training values, the interquartile mean of the views'
#    departures, 158 probes under the conditional guarantee, 100 held-out checks), 10 seeds, on the
#    nine MuJoCo panes (docs/results/sweeps/iqm25/). GALILAI_FIT_CACHE lets the horizontal-gravity
#    panes load the fits of the gravity panes (the same distribution and seeds) instead of redoing them.
# nine_panes GROUP: docs/results/sweeps/GROUP/<pane>-GROUP.toml for the nine MuJoCo panes, gravity panes
# first (their fits are the cache the horizontal-gravity panes load), into RUNS/GROUP.
nine_panes() {
  for pane in hopper-gravity-mass walker2d-gravity-mass halfcheetah-gravity-mass \
              hopper-gravity_x-mass walker2d-gravity_x-mass halfcheetah-gravity_x-mass \
              hopper-mass-friction walker2d-mass-friction halfcheetah-mass-friction; do
    galilai bench run "$HERE/sweeps/$1/$pane-$1.toml" --out "$RUNS/$1/$pane-$1" --workers 2
  done
}
export GALILAI_FIT_CACHE="$RUNS/fitcache"
nine_panes iqm25
# collect with: python docs/results/collect.py RUNS --groups iqm25

# 10. TriFinger's block-mass pane (MuJoCo engine) with the default fit on closed-loop pushes
#     (backend = "mujoco-push"), 4 seeds so far; and the PNN at the paper's settings on 12 cells of
#     each robot's gravity pane (seed 0 so far; `--seeds N` extends both).
galilai bench run "$HERE/sweeps/iqm25/trifinger-mujoco-block_mass-block_size-push.toml" \
  --out "$RUNS/push/trifinger-mujoco-block_mass-block_size-push" --seeds 4 --workers 1
# collect with: python docs/results/collect.py RUNS --groups push
for robot in hopper walker2d halfcheetah; do
  galilai bench run "$HERE/sweeps/pnn-paper/$robot-gravity-mass-pnn-paper.toml" --out "$RUNS/pnn-paper/$robot" \
    --seeds 1 --workers 2
done
# compare with: python benchmarks/pnn_subgrid_compare.py --seeds 0 --pnn RUNS/pnn-paper/*/results.db \
#   --galilai docs/results/iqm25/*-gravity-mass-iqm25/results.csv docs/results/panes10/*-gravity-mass/results.csv

# 11. The default with the robust outcome placement (placement = "outcome_iqm"), 10 seeds, on the
#     nine MuJoCo panes (docs/results/sweeps/robust25/), as step 9 ran the previous one.
export GALILAI_FIT_CACHE="$RUNS/fitcache-robust25"
nine_panes robust25
# TriFinger's MuJoCo block-mass pane on pushes with it, 4 seeds
galilai bench run "$HERE/sweeps/robust25/trifinger-mujoco-block_mass-block_size-push-robust25.toml" \
  --out "$RUNS/push-robust25/trifinger-mujoco-block_mass-block_size-push-robust25" --seeds 4 --workers 2
# collect with: python docs/results/collect.py RUNS --groups robust25 push-robust25
