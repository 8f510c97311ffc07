"""``casadi:PATH``: a serialized CasADi Function from ``harness export --format casadi``.

The function maps one ``x0 (n_x,1)`` and ``ref (cycles*n_r,1)`` to all ``cycles`` controls;
a batch is evaluated with ``Function.map``. Fewer cycles are answered by padding the
references (the recurrence is causal, so earlier columns do not see the padding).

Which policy kinds can run code from a file
-------------------------------------------
* ``package.module:factory`` and entry-point kinds import Python code: by design, that
  is what they are for.
* ``rmpc:PATH`` and ``mlp:PATH`` never run code from the file: checkpoints are read with
  ``torch.load(weights_only=True)`` (tensors and plain containers only) and sealed by
  digests (:mod:`harness.policies.checkpoint`).
* ``onnx:PATH`` runs the graph with ONNX Runtime's CPU provider; no custom-op library is
  registered, so a graph cannot pull in native code.
* ``casadi:PATH`` is refused *before* CasADi reads it if the file could load or build
  native code (below). ``casadi:PATH,allow_native`` is the explicit opt-in for a file you
  trust: it skips the scan, and ``Function.load`` may then ``dlopen`` libraries or run a
  compiler, as CasADi does.

Why: ``Function.load`` instantiates every function in the file while reading it. An
``external`` function ``dlopen``s the library it names (its constructors run at once), a
JIT function (``jit`` option) recompiles its source with a compiler command taken from
the file, or ``dlopen``s a library it names (``jit_serialize`` ``link``) or one it
carries and writes to disk (``embed``), and plugin objects (nlpsol, conic, linsol, ...)
load ``libcasadi_<kind>_<name>`` from CasADi's search path, which includes ``.``.

What :func:`scan_casadi` checks (CasADi's stream: every byte is two letters, low nibble
first, ``'a'`` = 0; strings are an int32 length and the bytes; a function is defined as
``'d'``, a null flag ``0`` and its class name):

1. the header: CasADi's check number, and the debug flag off (a debug stream interleaves
   descriptions, which would defeat the byte patterns below);
2. every function definition is an ``MXFunction`` or ``SXFunction`` (no ``External``,
   no plugin-based solver, interpolant, FMU, ...);
3. in every such function, the ``jit`` flag is off and ``jit_serialize`` is ``source``
   (found by parsing its header: name, flags, sparsities, input and output names);
4. no plugin object (``'d'``, plugin name, version, name: a linear solver, an importer) and
   no length-prefixed string naming a library (``.so``, ``.dll``, ``.dylib``), and none of
   the class names ``External``, ``Importer``, ``DllLibrary`` anywhere in the stream.

This is a scan of the stream, not a full parser: anything it does not recognise is
refused, and the opt-in is the way to load such a file on purpose.

Nothing a file sets may write files or print when the function runs; a harness export sets
none of these options, and a file that does is refused (``allow_native`` skips this check too).
CasADi's options of that kind (from ``Function.print_options``; the tests check that this list
covers every ``dump*``/``print*``/``verbose``/trace option that survives serialization):

* ``verbose`` (prints as the file is loaded and at every evaluation) and ``print_time`` (prints
  timings after every evaluation) are flags in each function's header, which CasADi cannot change
  after construction: :func:`printing_function` reads them from the stream before it is loaded;
* ``dump_in``/``dump_out``/``dump_trace`` write inputs, outputs and instruction traces as files
  into ``dump_dir`` (in ``dump_format``), ``print_in``/``print_out``/``print_instructions``
  print them (``print_canonical`` chooses how): loading evaluates nothing, so after loading
  :func:`writing_function` checks them on every function in the graph (it and every function it
  calls, at any depth) before it is ever called;
* ``dump`` (write the function itself on its first evaluation) is not serialized, so a file
  cannot set it.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterator
from pathlib import Path

import casadi
import numpy as np
from harness.policies.base import PolicyError, check_inputs, to_bounds
from harness.policies.export import pad_cycles, read_meta

from harness.problems import Problem

#: the spec suffix that opts in to native code: ``casadi:PATH,allow_native``
ALLOW_NATIVE = "allow_native"
#: function classes that only evaluate an expression graph
SAFE_CLASSES = (b"MXFunction", b"SXFunction")
_CHECK = 123456789012345  # CasADi's serialization sanity number, the stream's first int64
_FORBIDDEN = (b"External", b"Importer", b"DllLibrary")
_IDENT = re.compile(rb"[A-Za-z_][A-Za-z0-9_]*")
_FUNCTION = re.compile(rb"d\x00([\x01-\xff])\x00\x00\x00(?=[A-Za-z_])")
_PLUGIN = re.compile(rb"d([\x01-\xff])\x00\x00\x00")
_LIBRARY = re.compile(rb"[\x01-\xff]\x00\x00\x00")
_LIB_SUFFIX = re.compile(rb"\.(?:so|dll|dylib|bundle)(?:\.[0-9.]+)?", re.IGNORECASE)


def decode(data: bytes) -> bytes:
    """CasADi's text stream as the bytes its deserializer reads (``(c0-97) + (c1-97)*16`` mod 256)."""
    pairs = np.frombuffer(data[: len(data) // 2 * 2], dtype=np.uint8).astype(np.int32).reshape(-1, 2)
    return (((pairs[:, 0] - 97) + ((pairs[:, 1] - 97) << 4)) & 0xFF).astype(np.uint8).tobytes()


class _Reader:
    def __init__(self, data: bytes, pos: int) -> None:
        self.data, self.pos = data, pos

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise ValueError("truncated")
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def int32(self) -> int:
        return struct.unpack("<i", self.take(4))[0]

    def int64(self) -> int:
        return struct.unpack("<q", self.take(8))[0]

    def count(self) -> int:
        n = self.int64()
        if not 0 <= n <= len(self.data):
            raise ValueError("bad count")
        return n

    def string(self) -> bytes:
        return self.take(self.int32())

    def sparsity(self) -> None:
        flag = self.take(1)
        if flag == b"r":
            self.int64()
        elif flag == b"d":
            self.take(8 * self.count())
        else:
            raise ValueError("bad sparsity")


#: the flags each function header stores, in order (ProtoFunction's options)
HEADER_FLAGS = ("verbose", "print_time", "record_time", "regularity_check", "error_on_fail")
#: the header flags that make a function print (when loaded or evaluated)
PRINTING_FLAGS = ("verbose", "print_time")


def _header(data: bytes, pos: int) -> tuple[bytes, bytes, int, bytes]:
    """``(name, HEADER_FLAGS values, jit flag, jit_serialize)`` of the MX/SX function whose class
    name ends at ``pos``."""
    r = _Reader(data, pos)
    r.int32()  # ProtoFunction version
    name = r.string()
    flags = r.take(len(HEADER_FLAGS))
    r.int32()  # FunctionInternal version
    for _ in range(2):  # is_diff_in, is_diff_out
        r.take(r.count())
    for _ in range(2):  # sp_in, sp_out
        for _ in range(r.count()):
            r.sparsity()
    for _ in range(2):  # name_in, name_out
        for _ in range(r.count()):
            r.string()
    jit = r.take(1)[0]
    r.take(1)  # jit_cleanup
    return name, flags, jit, r.string()


class UnreadableStream(ValueError):
    """A stream the scan cannot follow (no CasADi header, truncated): never handed to CasADi."""


def _functions(stream: bytes) -> Iterator[tuple[bytes, tuple[bytes, bytes, int, bytes] | None]]:
    """Every function definition in a decoded stream: its class name and, for an MX/SX function,
    its :func:`_header` (None for other classes)."""
    for m in _FUNCTION.finditer(stream):
        end = m.end() + m.group(1)[0]
        name = stream[m.end() : end]
        if not _IDENT.fullmatch(name):
            continue
        if name not in SAFE_CLASSES:
            yield name, None
            continue
        try:
            yield name, _header(stream, end)
        except (ValueError, struct.error):
            raise UnreadableStream(f"the header of a {name.decode()} is truncated or malformed") from None


def _decoded(data: bytes) -> bytes:
    stream = decode(data)
    if len(stream) < 17 or struct.unpack_from("<q", stream)[0] != _CHECK:
        raise UnreadableStream("no CasADi serialization header")
    return stream


def scan_casadi(data: bytes) -> str | None:
    """Why a serialized Function could run native code when loaded, or None (see the module doc).

    Raises :class:`UnreadableStream` for a file that is not a CasADi stream this scan can read.
    """
    stream = _decoded(data)
    if stream[16] != 0:
        return "is a debug-mode CasADi stream, which this scan does not read"
    for name, header in _functions(stream):
        if header is None:
            return f"defines a function of class {name.decode()} (only MXFunction and SXFunction are read)"
        if header[2] != 0 or header[3] != b"source":
            return "has a JIT-compiled function (option jit / jit_serialize)"
    for m in _PLUGIN.finditer(stream):
        end = m.end() + m.group(1)[0]
        name = stream[m.end() : end]
        if len(name) < m.group(1)[0] or not re.fullmatch(rb"[!-~]+", name) or end + 8 > len(stream):
            continue
        version, length = struct.unpack_from("<ii", stream, end)
        if 1 <= version <= 63 and 0 <= length <= len(stream) - end - 8:
            return f"uses the plugin {name.decode()!r} (plugins are loaded as shared libraries)"
    for marker in _FORBIDDEN:
        if marker in stream:
            return f"mentions {marker.decode()} (a function backed by a shared library)"
    for m in _LIBRARY.finditer(stream):
        text = stream[m.end() : m.end() + m.group()[0]]
        if len(text) == m.group()[0] and re.fullmatch(rb"[ -~]+", text):
            suffix = _LIB_SUFFIX.search(text)
            if suffix and suffix.end() == len(text):
                return f"names the library {text.decode()!r}"
    return None


#: the options CasADi can reset after loading that write files or print, and their quiet defaults
QUIET_OPTIONS = (
    ("dump_in", False),
    ("dump_out", False),
    ("dump_trace", False),
    ("dump_dir", "."),
    ("dump_format", "mtx"),
    ("print_in", False),
    ("print_out", False),
    ("print_instructions", False),
    ("print_canonical", False),
)


def printing_function(data: bytes) -> tuple[str, list[str]] | None:
    """The first function in a scanned stream (:func:`scan_casadi`) with a :data:`PRINTING_FLAGS`
    flag set, and those flags, or None: read from the stream, since ``verbose`` prints while loading.
    """
    for _, header in _functions(_decoded(data)):
        if header is not None:
            name, flags = header[0], header[1]
            on = [flag for flag, value in zip(HEADER_FLAGS, flags, strict=True) if value]
            on = [flag for flag in on if flag in PRINTING_FLAGS]
            if on:
                return name.decode(errors="replace"), on
    return None


def writing_function(function: casadi.Function) -> tuple[str, list[str]] | None:
    """The first function in ``function``'s graph that writes files or prints when it is evaluated
    (:data:`QUIET_OPTIONS` not at their defaults), and those options, or None.

    CasADi has no getter for options: each option is set to its quiet value and the function's
    stream compared with the one before, which differs exactly when the file set it. Callers are
    checked before their callees, so a difference is the checked function's own.
    """
    for f in [function, *function.find_functions()]:
        changed = []
        for name, value in QUIET_OPTIONS:
            before = f.serialize()
            f.change_option(name, value)
            if f.serialize() != before:
                changed.append(name)
        if changed:
            return f.name(), changed
    return None


def _refuse_noisy(path: Path, found: tuple[str, list[str]] | None) -> None:
    if found is not None:
        name, options = found
        raise PolicyError(
            f"{path}: function {name!r} sets {', '.join(options)}, so it would write files or print each "
            f"time it is evaluated; refused (use casadi:{path},{ALLOW_NATIVE} only for a file you trust)"
        )


class CasadiPolicy:
    #: exported from a squashed network: ``mid + half tanh(y)`` is in the function
    squashed = True

    def __init__(self, path: Path, problem: Problem | None = None, allow_native: bool = False) -> None:
        meta, self.problem = read_meta(path, problem)
        if not allow_native:
            try:
                data = path.read_bytes()
            except OSError as err:
                raise PolicyError(f"cannot read {path}: {err.strerror or err}") from None
            try:
                why = scan_casadi(data)
            except UnreadableStream as err:
                raise PolicyError(f"{path} is not a loadable CasADi Function: {err}") from None
            if why is not None:
                raise PolicyError(
                    f"{path} {why}; refused because loading it could run native code "
                    f"(use casadi:{path},{ALLOW_NATIVE} only for a file you trust)"
                )
            _refuse_noisy(path, printing_function(data))
        try:
            self.function = casadi.Function.load(str(path))
        except RuntimeError as err:
            raise PolicyError(f"{path} is not a loadable CasADi Function: {err}".splitlines()[0]) from None
        if not allow_native:
            _refuse_noisy(path, writing_function(self.function))
        self.max_cycles = meta["cycles"]
        pb = self.problem
        expected = [(pb.n_x, 1), (self.max_cycles * pb.n_r, 1)]
        if (
            self.function.n_in() != 2
            or self.function.n_out() != 1
            or [self.function.size_in(i) for i in range(2)] != expected
            or self.function.size_out(0) != (self.max_cycles * pb.n_u, 1)
        ):
            raise PolicyError(
                f"{path}: function inputs/outputs do not match {path}.json "
                f"(x0 {pb.n_x}, ref {expected[1][0]}, u {self.max_cycles * pb.n_u})"
            )
        self.name = f"casadi:{path}"
        self._maps: dict[int, casadi.Function] = {}  # batch size -> mapped function (built once)

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        x0, ref = check_inputs(self, x0, ref)
        batch, cycles = ref.shape[:2]
        full = pad_cycles(ref, self.max_cycles).reshape(batch, -1)
        if batch not in self._maps:
            self._maps[batch] = self.function.map(batch)
        u = np.array(self._maps[batch](x0.T, full.T)).T
        # float32 weights: mid + half tanh can round past a bound by an ulp, as in the torch backend
        return to_bounds(self, u.reshape(batch, self.max_cycles, self.problem.n_u)[:, :cycles])


def parse_spec(arg: str | Path) -> tuple[Path, bool]:
    """``PATH`` or ``PATH,allow_native`` -> (path, allow_native)."""
    text = str(arg)
    suffix = f",{ALLOW_NATIVE}"
    if text.endswith(suffix):
        return Path(text[: -len(suffix)]), True
    return Path(text), False


def load_casadi(path: str | Path, problem: Problem | None = None) -> CasadiPolicy:
    """``casadi:PATH`` (scanned, see the module doc) or ``casadi:PATH,allow_native`` (trusted)."""
    file, allow_native = parse_spec(path)
    return CasadiPolicy(file, problem, allow_native)
