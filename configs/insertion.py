"""Bimanual Insertion: each arm grasps its object; the peg goes into the socket in mid-air (Grasp, Contact, Insert).

Launch (the paper's setting: 480x640, one camera, H = 40, S = 3, 100 demonstrations, 100k steps):

  python train.py --config configs/insertion.py --workdir runs/insertion

Variants by argument (comma-separated, key=value pairs too):

  python train.py --config configs/insertion.py:smoke --workdir /tmp/insertion    # minutes on a CPU
  python train.py --config configs/insertion.py:cpu --workdir runs/insertion_cpu     # small models for a 2-core CPU
  python train.py --config configs/insertion.py:act --workdir runs/insertion_act     # the ACT baseline
  python train.py --config configs/insertion.py:no_wpm,num_seeds=10 --workdir runs/insertion_no_wpm

Any field can then be overridden: --config.num_seeds=10 --config.optim.lr=3e-4 ...
Evaluate with: python evaluate.py --workdir runs/insertion --episodes 100
"""

from configs import common


def get_config(arg=None):
    return common.get_config("insertion", arg)
