"""The simulated world: MJX bimanual scenes for the paper's four tasks (imports nothing from wavelet_jax).

    import envs
    env = envs.make("transfer_cube", image_size=(240, 320), cameras=("top",))
    state = env.reset(key); state = env.step(state, action)
"""

from envs import cpu_linalg, small_linalg

cpu_linalg.install()  # before anything is compiled: see envs/cpu_linalg.py (a CPU hang in jaxlib's LAPACK batching)
small_linalg.install_from_env()  # opt-in (WAVELET_JAX_LINALG=unrolled): see envs/small_linalg.py

from envs.env import ACTION_SIZE, Env, EnvIds, EnvState, make  # noqa: E402
from envs.tasks import TASKS  # noqa: E402

__all__ = ["ACTION_SIZE", "Env", "EnvIds", "EnvState", "TASKS", "make"]
