"""Wall time of one full-protocol PNN detection on Hopper (the paper's settings).

The PNN detector's `detect` rolls the first-round experiments (20 x 20 plans of the paper's
search) out in the test env, trains a 10-member ensemble on those 24,000 transitions for 40
epochs and computes KL(f_test || f_train). The training-env model only has to exist for that, so
it is trained for one epoch here (the fit's time printed is that one-epoch fit's), and the threshold
is fixed (calibration repeats `detect`'s work once per calibration env and seed).

    python benchmarks/bench_pnn_detection.py [--threads N]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

import galilai_envs  # noqa: F401
from galilai_detect.pnn.detector import PNNDetector


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    train = [gym.make("GalilAI/Hopper-v0", do={"mass": float(m)}) for m in np.linspace(0.2, 2.0, 9)]
    det = PNNDetector(epochs=1, threshold=0.0, progress=False, verdict="paper")  # a fixed threshold: no calibration
    t = time.perf_counter()
    det.fit(train, seed=0)
    fit_1_epoch = time.perf_counter() - t
    n_train = det.model.fit_info.get("n_transitions")
    det.train_params["epochs"] = 40  # the paper's epochs for the test-env model
    t = time.perf_counter()
    d = det.detect(gym.make("GalilAI/Hopper-v0", do={"gravity": -19.6}))
    detect_time = time.perf_counter() - t
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; PNNDetector defaults "
          f"(M={det.model_params['ensemble_size']}, hidden {det.model_params['hidden_sizes']}, batch {det.train_params['batch_size']})")
    print(f"  fit: first-round search + {n_train} training transitions, 1 epoch: {fit_1_epoch:.1f} s")
    print(f"  one full-protocol detection ({d.info['n_transitions']} test transitions, 40 epochs): {detect_time:.1f} s "
          f"(score {d.score:.2f})")


if __name__ == "__main__":
    main()
