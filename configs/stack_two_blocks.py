"""Stack Two Blocks: two arms stack the blocks in sequence (Stack, Lift, Finish).

Launch (the paper's setting: 480x640, one camera, H = 40, S = 3, 100 demonstrations, 100k steps):

  python train.py --config configs/stack_two_blocks.py --workdir runs/stack_two_blocks

Variants by argument (comma-separated, key=value pairs too):

  python train.py --config configs/stack_two_blocks.py:smoke --workdir /tmp/stack_two_blocks    # minutes on a CPU
  python train.py --config configs/stack_two_blocks.py:cpu --workdir runs/stack_two_blocks_cpu     # small models for a 2-core CPU
  python train.py --config configs/stack_two_blocks.py:act --workdir runs/stack_two_blocks_act     # the ACT baseline
  python train.py --config configs/stack_two_blocks.py:no_wpm,num_seeds=10 --workdir runs/stack_two_blocks_no_wpm

Any field can then be overridden: --config.num_seeds=10 --config.optim.lr=3e-4 ...
Evaluate with: python evaluate.py --workdir runs/stack_two_blocks --episodes 100
"""

from configs import common


def get_config(arg=None):
    return common.get_config("stack_two_blocks", arg)
