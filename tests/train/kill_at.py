"""``python tests/train/kill_at.py CONFIG_JSON WORKDIR [POINT WHERE]``: what train.py runs (record the
missing episodes, then train), SIGKILLed at the first ``episodes.at_boundary(POINT, where)`` whose
``where`` is WHERE or ends with ``/WHERE`` (a step, a file name, ``checkpoints/8``)."""

import json
import os
import signal
import sys

import tests.conftest  # noqa: F401 -- the test processes' JAX settings and compilation cache
import ml_collections

import train
from wavelet_jax.data import episodes
from wavelet_jax.train import train_and_evaluate


def main(cfg_path, workdir, point="", where=""):
    def kill(p, w):
        if p == point and (str(w) == where or str(w).endswith("/" + where)):
            os.kill(os.getpid(), signal.SIGKILL)

    if point:
        episodes.at_boundary = kill
    config = ml_collections.ConfigDict(json.load(open(cfg_path)))
    train.record_missing(config)
    print(json.dumps(train_and_evaluate(config, workdir)), flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:])
