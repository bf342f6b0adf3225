"""wavelet-jax: the Wavelet Policy in JAX. ``wavelet_jax.load_policy(workdir, seed=0)`` gives a
trained policy one control step at a time (``wavelet_jax.deploy``)."""


def __getattr__(name):
    # Imported on first use: the data package's grain workers import their modules without jax.
    if name == "load_policy":
        from wavelet_jax.deploy import load_policy

        return load_policy
    raise AttributeError(f"module 'wavelet_jax' has no attribute {name!r}")
