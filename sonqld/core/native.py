"""The fused batch step (`batch_step.c`), compiled with gcc on first use and loaded with ctypes.

The shared library is built for this CPU (`-march=native`) into a cache directory keyed by the
source, the compiler flags and the machine, so the build (≈ 1 s) happens once per machine, as
numba's cache does for the sequential update: systemd's $CACHE_DIRECTORY for a service, else
$XDG_CACHE_HOME or ~/.cache; where that cannot be written (a read-only home), a temporary one
for this process. Where gcc is missing or the build fails, `load` returns None and the batch
update runs the same step in numba (`batch_kernel`: no compiler needed, ≈ 25 % slower).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import itertools
import logging
import operator
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("batch_step.c")
FLAGS = ("-O3", "-march=native", "-shared", "-fPIC", "-fno-math-errno")
PORTABLE_FLAGS = ("-O3", "-shared", "-fPIC", "-fno-math-errno", "-ffp-contract=off")
"""With $SONQLD_NATIVE_PORTABLE set: the architecture's baseline and no fused multiply-adds,
so every CPU (x86-64, aarch64) computes the same bits; slower than the -march=native build,
whose FMAs round differently (single trials follow the last bits; their statistics do not).
CI builds and tests this one too (tests/test_core.py)."""


def flags() -> tuple[str, ...]:
    return PORTABLE_FLAGS if os.environ.get("SONQLD_NATIVE_PORTABLE") else FLAGS


MAX_UNITS = 64
MAX_LAYERS = 3
"""batch_step.c's MAX_UNITS and MAX_LAYERS: `supports` says no before the C side would."""


def cache_dir() -> Path:
    if service_cache := os.environ.get("CACHE_DIRECTORY"):
        return Path(service_cache.split(":")[0])
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "sonqld"


def _build(compiler: str, library: Path) -> bool:
    """Compile into `library` (written whole, then renamed: concurrent builders race harmlessly)."""
    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=library.parent) as tmp:
        built = Path(tmp) / library.name
        result = subprocess.run(
            [compiler, *flags(), "-o", str(built), str(SOURCE)],
            capture_output=True,
            text=True,
            check=False,
        )
        if result.returncode != 0:
            log.warning(
                "building %s failed, the batch update runs on numba:\n%s",
                SOURCE.name,
                result.stderr,
            )
            return False
        built.replace(library)
    return True


@functools.cache
def load() -> ctypes.CDLL | None:
    """The compiled library, or None (logged once) where it cannot be built here."""
    compiler = shutil.which(os.environ.get("CC", "gcc"))
    if compiler is None:
        log.warning("no C compiler: the batch update runs on numba (slower)")
        return None
    source = SOURCE.read_bytes()
    key = hashlib.sha1(
        source + " ".join(flags()).encode() + compiler.encode() + _cpu_signature().encode()
    ).hexdigest()[:16]
    library = cache_dir() / f"batch_step-{key}.so"
    try:
        if not library.exists() and not _build(compiler, library):
            return None
    except OSError as error:
        log.info(
            "cannot write %s (%s): building the batch step for this process only",
            library.parent,
            error,
        )
        with tempfile.TemporaryDirectory(prefix="sonqld-") as private:
            # the library stays loaded once its file is gone
            own = Path(private) / library.name
            return _open(own) if _build(compiler, own) else None
    return _open(library)


def _open(library: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(library))
    lib.sonql_batch_step.restype = ctypes.c_int
    return lib


def _cpu_signature() -> str:
    """What `-march=native` compiles for: the CPU's model and flags (a home shared between
    machines must not hand one CPU's build to another)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.machine()
    wanted = ("model name", "flags", "Features", "CPU part")
    return platform.machine() + "".join(
        sorted({line for line in lines if line.split(":")[0].strip() in wanted})
    )


def supports(weights: list[torch.Tensor]) -> bool:
    """Whether the compiled step handles these augmented layers (CPU, float32, sizes)."""
    return (
        len(weights) <= MAX_LAYERS
        and all(w.device.type == "cpu" and w.dtype == torch.float32 for w in weights)
        and all(w.is_contiguous() and max(w.shape[1:]) <= MAX_UNITS for w in weights)
        and all(a.shape[2] == b.shape[1] for a, b in itertools.pairwise(weights))
        and weights[-1].shape[2] == 1
        and load() is not None
    )


def _ptr(a: NDArray[np.generic] | torch.Tensor) -> ctypes.c_void_p:
    return ctypes.c_void_p(a.data_ptr() if isinstance(a, torch.Tensor) else a.ctypes.data)


_last_call: tuple[tuple[object, ...], tuple[object, ...]] = ((), ())
"""The arrays of the last call and their checked ctypes arguments: a learner steps the same
arrays every iteration, and checking and wrapping them costs ≈ 25 µs a call. Holding the
arrays keeps their memory from being reused under the cached pointers."""


def _arguments(
    weights: list[torch.Tensor], arrays: tuple[NDArray[np.generic], ...]
) -> tuple[object, ...]:
    """The ctypes arguments up to `n_actions`, after checking every array's layout."""
    valid = arrays[4]
    n_nets, n_samples = valid.shape
    width = weights[0].shape[1]  # [s, a, 1]
    expected = {
        "inputs": (np.float32, (n_nets, n_samples, width)),
        "next_inputs": (np.float32, (n_nets, n_samples, width - 1)),
        "reward": (np.float32, (n_nets, n_samples)),
        "discount": (np.float32, (n_nets, n_samples)),
        "valid": (np.bool_, (n_nets, n_samples)),
        "scaled_actions": (np.float32, (arrays[5].size,)),
    }
    for a, (name, (dtype, shape)) in zip(arrays, expected.items(), strict=True):
        if a.dtype != dtype or a.shape != shape or not a.flags.c_contiguous:
            raise ValueError(
                f"{name}: the compiled step needs a C-contiguous {np.dtype(dtype)} array "
                f"{shape}, got {a.dtype} {a.shape}"
            )
    sizes = (ctypes.c_int * (len(weights) + 1))(width, *(w.shape[2] for w in weights))
    pointers = (ctypes.c_void_p * len(weights))(*(w.data_ptr() for w in weights))
    return (
        ctypes.c_int(n_nets),
        ctypes.c_int(n_samples),
        ctypes.c_int(len(weights)),
        sizes,
        pointers,
        *map(_ptr, arrays),
        ctypes.c_int(arrays[5].size),
    )


def batch_step(
    weights: list[torch.Tensor],
    inputs: NDArray[np.float32],
    next_inputs: NDArray[np.float32],
    reward: NDArray[np.float32],
    discount: NDArray[np.float32],
    valid: NDArray[np.bool_],
    scaled_actions: NDArray[np.float32],
    target_range: tuple[float, float],
    learning_rate: float,
    error_bound: float,
) -> NDArray[np.float32]:
    """`SONQL._step` in place on `weights`; returns the TD errors (zero where not valid,
    unclipped: `error_bound` bounds them in the gradient only)."""
    global _last_call
    lib = load()
    assert lib is not None, "call supports() first"
    arrays = (inputs, next_inputs, reward, discount, valid, scaled_actions)
    objects = (*weights, *arrays)
    cached, arguments = _last_call  # one read: threads stepping other learners only miss
    if len(cached) != len(objects) or not all(map(operator.is_, cached, objects)):
        arguments = _arguments(weights, arrays)
        _last_call = (objects, arguments)
    td = np.zeros(valid.shape, np.float32)
    status = lib.sonql_batch_step(
        *arguments,
        ctypes.c_float(target_range[0]),
        ctypes.c_float(target_range[1]),
        ctypes.c_float(learning_rate),
        ctypes.c_float(error_bound),
        _ptr(td),
    )
    if status != 0:
        raise ValueError(f"the compiled batch step refused these layer sizes (status {status})")
    return td
