"""Transfer Plus: transfer the blue box to the left arm and stack it on the red box (Lift, Stack, Finish).

Launch (the paper's setting: 480x640, one camera, H = 40, S = 3, 100 demonstrations, 100k steps):

  python train.py --config configs/transfer_plus.py --workdir runs/transfer_plus

Variants by argument (comma-separated, key=value pairs too):

  python train.py --config configs/transfer_plus.py:smoke --workdir /tmp/transfer_plus    # minutes on a CPU
  python train.py --config configs/transfer_plus.py:cpu --workdir runs/transfer_plus_cpu     # a 2-core CPU run that learns
  python train.py --config configs/transfer_plus.py:act --workdir runs/transfer_plus_act     # the ACT baseline
  python train.py --config configs/transfer_plus.py:no_wpm,num_seeds=10 --workdir runs/transfer_plus_no_wpm

Any field can then be overridden: --config.num_seeds=10 --config.optim.lr=3e-4 ...
Evaluate with: python evaluate.py --workdir runs/transfer_plus --episodes 100
"""

from configs import common


def get_config(arg=None):
    return common.get_config("transfer_plus", arg)
