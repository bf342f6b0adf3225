"""Transfer Cube: the right arm lifts the cube and hands it to the left arm (paper columns Touch, Lift, Transfer).

Launch (the paper's setting: 480x640, one camera, H = 40, S = 3, 100 demonstrations, 100k steps):

  python train.py --config configs/transfer_cube.py --workdir runs/transfer_cube

Variants by argument (comma-separated, key=value pairs too):

  python train.py --config configs/transfer_cube.py:smoke --workdir /tmp/transfer_cube    # minutes on a CPU
  python train.py --config configs/transfer_cube.py:cpu --workdir runs/transfer_cube_cpu     # small models for a 2-core CPU
  python train.py --config configs/transfer_cube.py:act --workdir runs/transfer_cube_act     # the ACT baseline
  python train.py --config configs/transfer_cube.py:no_wpm,num_seeds=10 --workdir runs/transfer_cube_no_wpm

Any field can then be overridden: --config.num_seeds=10 --config.optim.lr=3e-4 ...
Evaluate with: python evaluate.py --workdir runs/transfer_cube --episodes 100
"""

from configs import common


def get_config(arg=None):
    return common.get_config("transfer_cube", arg)
