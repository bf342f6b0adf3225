"""Import torchvision ImageNet weights (ResNet18, EfficientNet-B0) from a local file. Nothing is downloaded.

Files use torchvision's parameter names: ``.safetensors`` and ``.npz`` are read with numpy only;
``.pth`` / ``.pt`` (a ``state_dict``, or a dict holding one under ``"state_dict"`` / ``"model"``)
with ``torch.load(weights_only=True)`` when torch is installed. The loaders return host float32
Flax variables ``{"params", "batch_stats"}`` for backbones built with ``norm="frozen_bn"``. The
classifier and ``num_batches_tracked`` are ignored; any other missing or unexpected key, or a shape
mismatch, is a ValueError naming the key, the shapes and the file.

    python -m wavelet_jax.models.weights convert resnet18.pth resnet18.safetensors --arch resnet18
    python -m wavelet_jax.models.weights inspect resnet18.safetensors
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from wavelet_jax.models.efficientnet import EfficientNetB0
from wavelet_jax.models.resnet import ResNet18

ARCHS = ("resnet18", "efficientnet_b0")
WEIGHT_SUFFIXES = (".safetensors", ".npz", ".pth", ".pt")

# Flax leaf name -> torchvision tensor name suffix.
_LEAF_NAMES = {"kernel": "weight", "scale": "weight", "bias": "bias", "mean": "running_mean", "var": "running_var"}
# torchvision keys that carry no trunk weights.
_IGNORED_PREFIXES = {"resnet18": ("fc.",), "efficientnet_b0": ("classifier.",)}
_MAX_LISTED = 8

State = dict[str, np.ndarray]
FlaxPath = tuple[str, ...]


# Reading and writing torchvision-named files


def read_state_dict(path: str | Path) -> State:
    """Reads a torchvision-named weight file into ``{name: numpy array}``.

    FileNotFoundError: no such file; ValueError: unsupported extension, unreadable file, or not a
    name -> tensor mapping; ImportError: a ``.pth`` / ``.pt`` file without torch installed.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} does not exist")
    suffix = path.suffix.lower()
    if suffix not in WEIGHT_SUFFIXES:
        raise ValueError(f"weights file {path}: unsupported extension {suffix!r}; expected one of {WEIGHT_SUFFIXES}")
    if suffix == ".safetensors":
        from safetensors.numpy import load_file

        state = _guarded(path, lambda: dict(load_file(str(path))))
    elif suffix == ".npz":
        state = _guarded(path, lambda: _read_npz(path))
    else:
        state = _read_torch(path)
    if state and all(name.startswith("module.") for name in state):  # saved from DataParallel
        state = {name[len("module.") :]: value for name, value in state.items()}
    return state


def _guarded(path: Path, read: Callable[[], Any]) -> Any:
    """Runs a low-level reader; a corrupt or foreign file becomes a ValueError naming the file."""
    try:
        return read()
    except Exception as err:
        raise ValueError(f"weights file {path} could not be read as {path.suffix}: {type(err).__name__}: {err}") from err


def _read_npz(path: Path) -> State:
    with np.load(path, allow_pickle=False) as archive:
        return {name: archive[name] for name in archive.files}


def _read_torch(path: Path) -> State:
    try:
        import torch
    except ImportError as err:
        raise ImportError(
            f"weights file {path} is a torch file and torch is not installed; convert it where torch is "
            f"available (python -m wavelet_jax.models.weights convert {path} {path.with_suffix('.safetensors')} "
            f"--arch ...) or save the state_dict as .safetensors / .npz"
        ) from err
    obj = _guarded(path, lambda: torch.load(path, map_location="cpu", weights_only=True))
    if isinstance(obj, Mapping):
        for wrapper in ("state_dict", "model"):
            if isinstance(obj.get(wrapper), Mapping):
                obj = obj[wrapper]
                break
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"weights file {path} does not hold a state_dict (a mapping of names to tensors)")
    state = {}
    for name, tensor in obj.items():
        tensor = tensor.detach().cpu()
        if tensor.is_floating_point():
            tensor = tensor.to(torch.float32)  # numpy has no bfloat16
        state[name] = tensor.numpy()
    return state


def write_state_dict(path: str | Path, state: Mapping[str, np.ndarray]) -> None:
    """Writes ``{torchvision name: array}`` to ``.safetensors`` or ``.npz`` (chosen by the extension)."""
    path = Path(path)
    suffix = path.suffix.lower()
    arrays = {name: np.ascontiguousarray(np.asarray(value)) for name, value in state.items()}
    if suffix == ".safetensors":
        from safetensors.numpy import save_file

        save_file(arrays, str(path))
    elif suffix == ".npz":
        np.savez(path, **arrays)
    else:
        raise ValueError(f"cannot write weights file {path}: unsupported extension {suffix!r}; expected .safetensors or .npz")


# Name mapping Flax <-> torchvision


def _leaf_name(path: FlaxPath) -> str:
    leaf = path[-1]
    if leaf not in _LEAF_NAMES:
        raise ValueError(f"no torchvision name for Flax variable {'/'.join(path)}")
    return _LEAF_NAMES[leaf]


def _resnet18_name(path: FlaxPath) -> str:
    """('params', 'layer2_0', 'downsample_norm', 'scale') -> 'layer2.0.downsample.1.weight'."""
    parts: list[str] = []
    for module in path[1:-1]:
        if module.startswith("layer"):
            parts.extend(module.split("_"))
        elif module == "downsample_conv":
            parts.extend(("downsample", "0"))
        elif module == "downsample_norm":
            parts.extend(("downsample", "1"))
        else:  # conv1, conv2, norm1 -> bn1, norm2 -> bn2
            parts.append(module.replace("norm", "bn"))
    return ".".join(parts + [_leaf_name(path)])


_MBCONV_PARTS = ("expand", "dw", "se", "project")


def _efficientnet_b0_namer(flat_paths: Sequence[FlaxPath]) -> Callable[[FlaxPath], str]:
    """Builds the Flax -> torchvision namer; block indices depend on which blocks have an expand conv."""
    with_expand = {p[1] for p in flat_paths if len(p) > 2 and p[2] == "expand_conv"}
    n_stages = max((int(p[1][5:].split("_")[0]) for p in flat_paths if p[1].startswith("stage")), default=0)

    def name(path: FlaxPath) -> str:
        module = path[1]
        if module in ("stem_conv", "stem_norm", "head_conv", "head_norm"):
            feature = 0 if module.startswith("stem") else n_stages + 1
            return f"features.{feature}.{0 if module.endswith('conv') else 1}.{_leaf_name(path)}"
        if module.startswith("stage"):
            stage, block = module[5:].split("_")
            part = path[2]
            kind = part.split("_")[0]
            index = _MBCONV_PARTS.index(kind) - (0 if module in with_expand else 1)
            prefix = f"features.{stage}.{block}.block.{index}"
            if kind == "se":  # se/fc1, se/fc2 keep their names
                return f"{prefix}.{path[3]}.{_leaf_name(path)}"
            return f"{prefix}.{0 if part.endswith('conv') else 1}.{_leaf_name(path)}"
        raise ValueError(f"no torchvision name for Flax variable {'/'.join(path)}")

    return name


def _namer(arch: str, flat_paths: Sequence[FlaxPath]) -> Callable[[FlaxPath], str]:
    if arch == "resnet18":
        return _resnet18_name
    if arch == "efficientnet_b0":
        return _efficientnet_b0_namer(flat_paths)
    raise ValueError(f"unknown arch {arch!r}; expected one of {ARCHS}")


def _to_torch_layout(array: np.ndarray) -> np.ndarray:
    """Flax HWIO conv kernels -> PyTorch OIHW; other leaves unchanged."""
    return np.transpose(array, (3, 2, 0, 1)) if array.ndim == 4 else array


def _to_flax_layout(array: np.ndarray) -> np.ndarray:
    """PyTorch OIHW conv weights -> Flax HWIO; other leaves unchanged."""
    return np.transpose(array, (2, 3, 1, 0)) if array.ndim == 4 else array


def _torch_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    return (shape[3], shape[2], shape[0], shape[1]) if len(shape) == 4 else tuple(shape)


# State dict -> Flax variables


def abstract_variables(arch: str, **arch_kwargs: Any) -> dict:
    """Shapes (``jax.ShapeDtypeStruct``) of the frozen-BN variables of ``arch``; nothing is allocated."""
    if arch == "resnet18":
        model = ResNet18(norm="frozen_bn", **arch_kwargs)
    elif arch == "efficientnet_b0":
        model = EfficientNetB0(norm="frozen_bn", **arch_kwargs)
    else:
        raise ValueError(f"unknown arch {arch!r}; expected one of {ARCHS}")
    dummy = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
    return jax.eval_shape(model.init, jax.random.key(0), dummy)


def _describe(arch: str, arch_kwargs: Mapping[str, Any]) -> str:
    options = ", ".join(f"{k}={v}" for k, v in sorted(arch_kwargs.items()))
    return f"{arch}({options})" if options else arch


def _natural(key: str) -> tuple:
    """'features.10.0.weight' sorts after 'features.9.0.weight'."""
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in key.split("."))


def _fail(problems: list[str], source: str, model: str) -> None:
    listed = "\n  ".join(problems[:_MAX_LISTED])
    more = f"\n  ... and {len(problems) - _MAX_LISTED} more" if len(problems) > _MAX_LISTED else ""
    raise ValueError(f"weights file {source} does not fit {model}: {len(problems)} problem(s):\n  {listed}{more}")


def state_dict_to_variables(state: Mapping[str, np.ndarray], arch: str, source: str = "<state_dict>", **arch_kwargs: Any) -> dict:
    """``{torchvision name: array}`` -> numpy float32 Flax variables ``{"params", "batch_stats"}`` of
    ``arch`` built with ``norm="frozen_bn"`` and ``arch_kwargs`` (``width``; ``width_mult``,
    ``depth_mult``), which must match; ``source`` names the file in errors."""
    abstract = abstract_variables(arch, **arch_kwargs)
    flat = traverse_util.flatten_dict(abstract)
    namer = _namer(arch, list(flat))
    model = _describe(arch, arch_kwargs)
    problems: list[str] = []
    out: dict[FlaxPath, np.ndarray] = {}
    used: set[str] = set()
    # Problems are listed in torchvision's module order (params first), easier to read than Flax's.
    order = sorted(flat, key=lambda path: (path[0] != "params", _natural(namer(path))))
    for path in order:
        leaf = flat[path]
        key = namer(path)
        expected = _torch_shape(leaf.shape)
        if key not in state:
            problems.append(f"missing key {key!r} (expected shape {expected})")
            continue
        used.add(key)
        value = np.asarray(state[key])
        if tuple(value.shape) != expected:
            problems.append(f"key {key!r} has shape {tuple(value.shape)}, expected {expected}")
            continue
        if not np.issubdtype(value.dtype, np.floating):
            problems.append(f"key {key!r} has dtype {value.dtype}, expected a floating dtype")
            continue
        out[path] = _to_flax_layout(value.astype(np.float32))
    ignored = _IGNORED_PREFIXES[arch]
    for key in sorted(set(state) - used):
        if key.endswith("num_batches_tracked") or key.startswith(ignored):
            continue
        problems.append(f"unexpected key {key!r} with shape {tuple(np.shape(state[key]))}")
    if problems:
        hint = f" (none of the {len(flat)} expected keys is present: is this file for {arch}?)" if not used else ""
        _fail(problems, source, model + hint)
    return traverse_util.unflatten_dict(out)


def variables_to_state_dict(variables: Mapping[str, Any], arch: str) -> State:
    """Inverse of ``state_dict_to_variables``: frozen-BN Flax variables -> ``{torchvision name: array}``."""
    if "batch_stats" not in variables:
        raise ValueError(
            f"variables_to_state_dict({arch!r}) needs norm='frozen_bn' variables (with batch_stats); "
            f"got collections {sorted(variables)}"
        )
    flat = traverse_util.flatten_dict({k: dict(variables[k]) for k in ("params", "batch_stats")})
    namer = _namer(arch, list(flat))
    return {namer(path): _to_torch_layout(np.asarray(value, np.float32)) for path, value in flat.items()}


def load_variables(path: str | Path, arch: str, **arch_kwargs: Any) -> dict:
    """A torchvision-named file as variables of ``arch`` (see ``state_dict_to_variables``); for
    ResNet18 a missing or None ``width`` is the file's (``conv1.weight.shape[0]``)."""
    state = read_state_dict(path)
    if arch == "resnet18" and arch_kwargs.get("width") is None:
        arch_kwargs["width"] = int(np.shape(state["conv1.weight"])[0]) if "conv1.weight" in state else 64
    return state_dict_to_variables(state, arch, source=str(path), **arch_kwargs)


def convert_file(src: str | Path, dst: str | Path, arch: str, **arch_kwargs: Any) -> int:
    """Validates ``src`` against ``arch`` and writes its trunk weights, torchvision-named without the
    classifier and ``num_batches_tracked``, to ``dst``; returns the tensor count."""
    variables = load_variables(src, arch, **arch_kwargs)
    state = variables_to_state_dict(variables, arch)
    write_state_dict(dst, state)
    return len(state)


def graft_variables(variables: Mapping[str, Any], pretrained: Mapping[str, Any], at: Sequence[str]) -> dict:
    """``variables`` with ``pretrained``'s collections placed under module path ``at``; the leaves must
    match the subtree's one to one with equal shapes (else a ValueError naming the path)."""
    at = tuple(at)
    result = {name: dict(collection) for name, collection in variables.items()}
    for collection, tree in pretrained.items():
        target = result.get(collection)
        for part in at:
            target = target.get(part) if isinstance(target, Mapping) else None
        where = f"{collection}/{'/'.join(at)}"
        if not isinstance(target, Mapping):
            raise ValueError(f"graft_variables: the model has no variables at {where}")
        have = traverse_util.flatten_dict(dict(target))
        new = traverse_util.flatten_dict(dict(tree))
        missing = sorted(set(have) - set(new))
        extra = sorted(set(new) - set(have))
        if missing or extra:
            raise ValueError(
                f"graft_variables at {where}: the pretrained tree does not match the model "
                f"(missing {['/'.join(p) for p in missing[:_MAX_LISTED]]}, "
                f"unexpected {['/'.join(p) for p in extra[:_MAX_LISTED]]})"
            )
        for key, value in new.items():
            if tuple(np.shape(value)) != tuple(have[key].shape):
                raise ValueError(
                    f"graft_variables at {where}/{'/'.join(key)}: pretrained shape {tuple(np.shape(value))}, "
                    f"model shape {tuple(have[key].shape)}"
                )
        flat_collection = traverse_util.flatten_dict(result[collection])
        for key, value in new.items():
            flat_collection[at + key] = jnp.asarray(value, have[key].dtype)
        result[collection] = traverse_util.unflatten_dict(flat_collection)
    return result


# Command line


def _arch_kwargs(args: argparse.Namespace) -> dict:
    if args.arch == "resnet18":
        return {"width": args.width}
    return {"width_mult": args.width_mult, "depth_mult": args.depth_mult}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m wavelet_jax.models.weights",
        description=(
            "Convert and inspect torchvision ResNet18 / EfficientNet-B0 weight files for wavelet-jax. "
            "Nothing is downloaded: get the torchvision .pth yourself, convert it once where torch is "
            "installed, then load the .safetensors / .npz anywhere."
        ),
    )
    commands = parser.add_subparsers(dest="command", required=True)
    convert = commands.add_parser(
        "convert",
        help="validate a weight file against an arch and write its trunk weights as .safetensors or .npz",
        description="Reads IN (.pth/.pt needs torch; .safetensors/.npz do not), checks every key and shape "
        "against the arch, and writes OUT with torchvision's names minus the classifier.",
    )
    convert.add_argument("src", metavar="IN", help="torchvision-named weights (.pth, .pt, .safetensors, .npz)")
    convert.add_argument("dst", metavar="OUT", help="output file (.safetensors or .npz)")
    convert.add_argument("--arch", required=True, choices=ARCHS, help="which backbone the file holds")
    convert.add_argument("--width", type=int, default=None, help="resnet18 only: base width (default: the file's)")
    convert.add_argument("--width-mult", type=float, default=1.0, help="efficientnet_b0 only (default 1.0)")
    convert.add_argument("--depth-mult", type=float, default=1.0, help="efficientnet_b0 only (default 1.0)")
    inspect = commands.add_parser("inspect", help="list the tensors of a weight file", description="Prints name, shape and dtype of every tensor, and the total entry count.")
    inspect.add_argument("file", help="weights file (.pth, .pt, .safetensors, .npz)")
    args = parser.parse_args(argv)
    try:
        return _run(args)
    except (OSError, ImportError, ValueError) as err:  # bad files: one clear line, no traceback
        print(f"error: {err}", file=sys.stderr)
        return 1


def _run(args: argparse.Namespace) -> int:
    if args.command == "convert":
        count = convert_file(args.src, args.dst, args.arch, **_arch_kwargs(args))
        print(f"wrote {count} tensors ({args.arch}) to {args.dst}")
        return 0
    state = read_state_dict(args.file)
    for name in sorted(state):
        print(f"{name:60s} {str(tuple(state[name].shape)):22s} {state[name].dtype}")
    print(f"{len(state)} tensors, {sum(int(np.prod(v.shape)) for v in state.values()):,} entries")
    return 0


if __name__ == "__main__":
    sys.exit(main())
