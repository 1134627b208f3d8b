"""NumPy's sort of integer keys inside a jitted program on a CPU, as an XLA FFI handler.

XLA:CPU sorts with a comparison sort: 3.15M int64 keys take 230-250 ms, NumPy's vectorised
sort 28-40 ms (BENCHMARKS.md, "Grid build"). A `jax.pure_callback` was as fast but
``device_put``s its arguments onto CPU device 0 first, and that could deadlock behind the
program that called it; an FFI handler reads and writes the program's own buffers, so
nothing waits on a device, and a program that holds one is kept in JAX's compilation cache.

The handler is a `ctypes` function that speaks XLA's typed FFI C ABI (the few structs of
``xla/ffi/api/c_api.h`` it reads, version 0.x), so the package needs no compiled extension.
`available` registers it and checks it once per process on a small sort; where that fails
(an ABI this module does not speak, no ``jax.ffi``) `sort` is XLA's sort, as it is on every
platform but the CPU.

On AMD Zen 4 NumPy's AVX-512 sort is 5x slower than its AVX2 one (Zen 4 microcodes the
compress-store it partitions with: 190 against 36 ms for 3.15M int64 keys), and NumPy picks
the AVX-512 one there; `_row_sort` then calls NumPy's AVX2 sort directly (`KERNELS`).
"""

from __future__ import annotations

import ctypes
import functools
import threading

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["available", "sort", "TARGET"]

#: the FFI target name the handler is registered under (named in the compiled programs)
TARGET = "jaxcgt_numpy_sort"


class _Extension(ctypes.Structure):
    pass


_Extension._fields_ = [("struct_size", ctypes.c_size_t), ("type", ctypes.c_int),
                       ("next", ctypes.POINTER(_Extension))]


class _Version(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("major_version", ctypes.c_int), ("minor_version", ctypes.c_int)]


class _Buffer(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("dtype", ctypes.c_int), ("data", ctypes.c_void_p), ("rank", ctypes.c_int64),
                ("dims", ctypes.POINTER(ctypes.c_int64))]


class _Args(ctypes.Structure):                   # XLA_FFI_Args and XLA_FFI_Rets alike
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("size", ctypes.c_int64), ("types", ctypes.POINTER(ctypes.c_int)),
                ("args", ctypes.POINTER(ctypes.c_void_p))]


class _Attrs(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("size", ctypes.c_int64), ("types", ctypes.c_void_p),
                ("names", ctypes.c_void_p), ("attrs", ctypes.c_void_p)]


class _CallFrame(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t),
                ("extension_start", ctypes.POINTER(_Extension)),
                ("api", ctypes.c_void_p), ("ctx", ctypes.c_void_p), ("stage", ctypes.c_int),
                ("args", _Args), ("rets", _Args), ("attrs", _Attrs),
                ("future", ctypes.c_void_p)]


class _Metadata(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("api_version", _Version),
                ("traits", ctypes.c_uint32), ("state_type_id", ctypes.c_int64)]


class _MetadataExtension(ctypes.Structure):
    _fields_ = [("extension_base", _Extension), ("metadata", ctypes.POINTER(_Metadata))]


class _ErrorArgs(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("message", ctypes.c_char_p), ("errc", ctypes.c_int)]


class _Api(ctypes.Structure):                    # its head, up to XLA_FFI_Error_Create
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("api_version", _Version), ("internal_api", ctypes.c_void_p),
                ("error_create", ctypes.CFUNCTYPE(ctypes.c_void_p,
                                                  ctypes.POINTER(_ErrorArgs)))]


def _size_to(struct, field: str) -> int:
    """``XLA_FFI_STRUCT_SIZE``: the bytes up to and including ``field``."""
    f = getattr(struct, field)
    return f.offset + f.size


_FRAME_SIZE = _size_to(_CallFrame, "attrs")
_BUFFER_SIZE = _size_to(_Buffer, "dims")
_ARGS_SIZE = _size_to(_Args, "args")
_METADATA_SIZE = _size_to(_Metadata, "traits")
_EXTENSION_METADATA, _EXECUTE, _BUFFER_TYPE, _INVALID_ARGUMENT = 1, 3, 1, 3
_API_MAJOR, _API_MINOR = 0, 1                   # what the metadata query is told
_DTYPES = {4: np.dtype(np.int32), 5: np.dtype(np.int64)}


def _array(address: int) -> np.ndarray:
    """The ``XLA_FFI_Buffer`` at ``address`` as a NumPy view of XLA's memory."""
    buf = _Buffer.from_address(address)
    if buf.struct_size < _BUFFER_SIZE or buf.dtype not in _DTYPES:
        raise ValueError("an int32 or int64 buffer expected")
    shape = tuple(buf.dims[i] for i in range(buf.rank))
    dtype = _DTYPES[buf.dtype]
    size = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if size == 0:
        return np.zeros(shape, dtype)
    return np.frombuffer((ctypes.c_char * size).from_address(buf.data), dtype).reshape(shape)


def _one_buffer(args: _Args) -> np.ndarray:
    if args.struct_size < _ARGS_SIZE or args.size != 1 or args.types[0] != _BUFFER_TYPE:
        raise ValueError("one buffer expected")
    return _array(args.args[0])


def _metadata(extension) -> None:
    """Answer XLA's metadata query: the ABI version this handler speaks, no traits."""
    ext = ctypes.cast(extension, ctypes.POINTER(_MetadataExtension)).contents
    meta = ext.metadata.contents
    if meta.struct_size < _METADATA_SIZE:
        raise ValueError("XLA_FFI_Metadata is smaller than expected")
    meta.api_version.struct_size = _size_to(_Version, "minor_version")
    meta.api_version.extension_start = None
    meta.api_version.major_version = _API_MAJOR
    meta.api_version.minor_version = _API_MINOR
    meta.traits = 0


def _handle(frame_ptr):
    """``XLA_FFI_Handler``: the output is the input sorted along its last axis (with
    ``vmap``, a batch of rows). Returns NULL, or an ``XLA_FFI_Error`` that XLA raises."""
    frame = frame_ptr.contents
    try:
        if frame.struct_size < _FRAME_SIZE:
            raise ValueError("XLA_FFI_CallFrame is smaller than expected")
        ext = frame.extension_start
        if ext and ext.contents.type == _EXTENSION_METADATA:
            _metadata(ext)
            return None
        if frame.stage != _EXECUTE:
            return None
        src, dst = _one_buffer(frame.args), _one_buffer(frame.rets)
        if src.shape != dst.shape or src.dtype != dst.dtype:
            raise ValueError("the output must have the input's shape and type")
        if dst.ctypes.data != src.ctypes.data:
            dst[...] = src
        _row_sort(dst)
        return None
    except Exception as exc:                    # XLA must get an error, never an exception
        return _error(frame.api, f"{TARGET}: {type(exc).__name__}: {exc}")


def _error(api: int, message: str):
    api = _Api.from_address(api)
    args = _ErrorArgs(struct_size=_size_to(_ErrorArgs, "errc"), extension_start=None,
                      message=message.encode(), errc=_INVALID_ARGUMENT)
    return api.error_create(ctypes.byref(args))


#: the sorts a handler may run: NumPy's own dispatch (``ndarray.sort``), or NumPy's AVX2
#: sort called by its symbol (the same sort NumPy picks on CPUs without AVX-512)
KERNELS = ("numpy", "avx2")
_AVX2_SYMBOLS = {np.dtype(np.int32): "_ZN2np10qsort_simd12QSort_X86_V3IiEEvPT_l",
                 np.dtype(np.int64): "_ZN2np10qsort_simd12QSort_X86_V3IlEEvPT_l"}


def _row_sort(a: np.ndarray) -> None:
    """Sort ``a`` (C-contiguous) in place along its last axis with the `kernel` chosen."""
    funcs = _avx2_sorts() if _state["kernel"] == "avx2" else None
    if a.size == 0:
        return
    if funcs is None or not a.flags.c_contiguous:
        a.sort(axis=-1)                         # releases the GIL while it sorts
        return
    rows = a.reshape(-1, a.shape[-1]) if a.ndim else a.reshape(1, 1)
    func, step = funcs[a.dtype], rows.shape[1] * a.dtype.itemsize
    for i in range(rows.shape[0]):              # a ctypes call releases the GIL too
        func(rows.ctypes.data + i * step, rows.shape[1])


@functools.lru_cache(maxsize=None)
def _avx2_sorts():
    """``{dtype: QSort}``: NumPy's AVX2 sorts by their exported symbols, or None where this
    NumPy does not export them."""
    try:
        from numpy._core import _multiarray_umath as umath
        lib = ctypes.CDLL(umath.__file__)
        funcs = {}
        for dtype, name in _AVX2_SYMBOLS.items():
            func = getattr(lib, name)
            func.restype, func.argtypes = None, [ctypes.c_void_p, ctypes.c_ssize_t]
            funcs[dtype] = func
        return funcs
    except (ImportError, AttributeError, OSError):
        return None


def _zen4() -> bool:
    """An AMD family 19h CPU with AVX-512 (Zen 4), where NumPy's AVX-512 sort is slow."""
    try:
        from numpy._core import _multiarray_umath as umath
        features = umath.__cpu_features__
        with open("/proc/cpuinfo") as f:
            head = f.read(4096)
    except (ImportError, AttributeError, OSError):
        return False
    fields = dict(line.split(":", 1) for line in head.splitlines() if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    return (fields.get("vendor_id") == "AuthenticAMD" and fields.get("cpu family") == "25"
            and bool(features.get("AVX512_SKX")) and bool(features.get("AVX2")))


def kernel() -> str:
    """The sort this process's handler runs (one of `KERNELS`; chosen by `available`)."""
    available()
    return _state["kernel"]


_HANDLER = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.POINTER(_CallFrame))(_handle)
_state = {"available": None, "kernel": "numpy"}
_lock = threading.Lock()


def _ffi_sort(key):
    return _primitive().bind(key)


@functools.lru_cache(maxsize=None)
def _primitive():
    """The handler as a JAX primitive: an output like its input, sorted rows under ``vmap``,
    no derivative (integer keys have none), and a JAX effect but no side effect in XLA.

    The effect makes JAX wait for every program holding the sort before it tears its
    clients down at exit (`jax.effects_barrier`): a handler that starts then would wait for
    the GIL while the exiting thread, holding it, waits for XLA's threads (measured: a
    script that exits with builds in flight hung). No side effect in XLA, so that XLA's
    partitioner may still place it in a program over several devices (a side-effecting
    custom call needs a sharding there)."""
    from jax._src import effects
    from jax.extend.core import Primitive
    from jax.interpreters import batching, mlir

    class HostWork(effects.Effect):
        pass
    work = HostWork()

    for allowed in (effects.lowerable_effects, effects.control_flow_allowed_effects,
                    effects.custom_derivatives_allowed_effects,
                    effects.remat_allowed_effects):
        allowed.add_type(HostWork)
    prim = Primitive(TARGET)
    prim.def_effectful_abstract_eval(lambda key: (key, {work}))

    def batched(args, dims):
        return prim.bind(jnp.moveaxis(args[0], dims[0], 0)), 0
    batching.primitive_batchers[prim] = batched
    mlir.register_lowering(prim, jax.ffi.ffi_lowering(TARGET, operand_output_aliases={0: 0}),
                           platform="cpu")
    return prim


def _self_test() -> bool:
    """Register the handler and check it on a batch of int32 rows and on int64 keys (with
    NumPy's AVX2 sort on a Zen 4, and NumPy's own sort where that fails)."""
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(_HANDLER), platform="cpu")
    if _zen4() and _avx2_sorts() is not None:
        _state["kernel"] = "avx2"
        if _checks_pass():
            return True
    _state["kernel"] = "numpy"
    return _checks_pass()


def _checks_pass() -> bool:
    rng = np.random.default_rng(0)
    rows = rng.integers(-(1 << 31), (1 << 31) - 1, (3, 1000)).astype(np.int32)
    cpu = jax.local_devices(backend="cpu")[0]     # this process's (with jax.distributed)
    with jax.transfer_guard("allow"):
        got = np.asarray(jax.jit(jax.vmap(_ffi_sort))(jax.device_put(rows, cpu)))
        ok = np.array_equal(got, np.sort(rows, axis=-1))
        with jax.enable_x64(True):
            wide = rng.integers(-(1 << 62), 1 << 62, 20_000)
            got = np.asarray(jax.jit(_ffi_sort)(jax.device_put(wide, cpu)))
            ok = ok and got.dtype == np.int64 and np.array_equal(got, np.sort(wide))
    return bool(ok)


def available() -> bool:
    """Whether `sort` runs NumPy's sort on a CPU in this process (checked once, on a thread
    of its own: a caller may be inside a trace, whose state is per thread)."""
    with _lock:
        if _state["available"] is None:
            result = []
            check = threading.Thread(target=lambda: result.append(_checked()), daemon=True)
            check.start()
            check.join()
            _state["available"] = bool(result and result[0])
        return _state["available"]


def _checked() -> bool:
    try:
        return hasattr(jax, "ffi") and _self_test()
    except Exception:                           # an ABI or a JAX this module does not speak
        return False


def sort(key):
    """``lax.sort(key)`` of int32 or int64 keys (last axis); NumPy's sort on a CPU where
    `available`, XLA's elsewhere. The same result either way, bit for bit."""
    if np.dtype(key.dtype) not in _DTYPES.values():
        raise TypeError(f"integer keys (int32 or int64) expected, got {key.dtype}")
    if not available():
        return lax.sort(key)
    return _platform_sort(key)


@jax.jit                                        # a primitive with no eager rule: always staged
def _platform_sort(key):
    return lax.platform_dependent(key, cpu=_ffi_sort, default=lax.sort)
