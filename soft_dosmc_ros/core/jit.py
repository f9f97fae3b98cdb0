"""How the core compiles its per-tick mathematics: numba, nopython mode, cached on disk.

Every kernel of ``core/`` is declared with :func:`kernel` (``numba.njit(nogil=True)`` with an
on-disk cache: nopython mode only, float64 arrays in and out, the machine code written to the
cache on first use and loaded from it by every later process). The Python classes of the core
(``Arm``, the laws, the observer, the plant) validate their arguments at the boundary and
call these kernels; nothing above ``core/`` calls a kernel directly.

Where the cache lives (:data:`CACHE_SOURCE`, :func:`cache_root`), first match wins:

1. ``NUMBA_CACHE_DIR`` when it is set (numba's own variable: share one cache between users,
   put it on a tmpfs, or point a service at a directory it owns);
2. next to the sources (numba's ``__pycache__`` per package directory) when every directory
   of ``core/`` is writable: a source checkout, a ``pip install -e``;
3. ``$XDG_CACHE_HOME/soft_dosmc_ros/numba`` (default ``~/.cache/soft_dosmc_ros/numba``)
   otherwise: a system install (``/opt/ros/jazzy``) or a colcon install owned by another
   user is read-only;
4. ``<tmp>/soft_dosmc_ros-<uid>/numba`` (mode 0700, owned by this user, else refused) when
   there is no writable home either (a service account whose home is ``/nonexistent``);
5. none: the kernels compile in every process (a warning says so once).

Cases 3 and 4 export ``NUMBA_CACHE_DIR``, so child processes use the same directory.

Invalidation. numba keys a kernel's cache on the contents of its own source file only: a
kernel that calls a kernel of another file, or reads a constant of another module, would
keep loading the machine code built from the *old* callee after that file changed (numba
freezes callees and globals at compile time). So every kernel's cache stamp here also holds
a digest of its file and of every ``core/`` file that file imports, transitively
(:func:`source_digest`, from the import statements), and the options given to numba: a
change recompiles the kernels that can reach it, and no others; stale entries are
overwritten in place (no growth).

:data:`KERNELS` lists every kernel by qualified name, for the warm-up (``soft-dosmc
warmup``) and for the test that each one really compiled in nopython mode;
:func:`kernel_states` says, per kernel, whether this process compiled it, loaded it from the
cache, or finds it only on disk (a kernel called from other kernels alone is linked into
their machine code, so a process that loads them from the cache never touches it).

numba itself is imported on the first :func:`kernel` (or ``prange``), not by importing this
module: the cache location and the warm-up marker (:func:`warm_marker`, which the scripts
read to skip a warm-up that already ran) cost no LLVM. The first :func:`kernel` also
initialises numba's CPU target (:func:`prepare`), which numba would otherwise do on the
first call of a kernel: a node pays it before READY instead of on its first tick.
"""
from __future__ import annotations

import functools
import hashlib
import inspect
import os
import re
import stat
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

_THIS_FILE = Path(__file__).resolve()
_PACKAGE_DIR = _THIS_FILE.parents[1]
_CORE_DIR = _PACKAGE_DIR / "core"


def default_cache_dir() -> Path:
    """The per-user cache directory used when the package directory is read-only."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "soft_dosmc_ros" / "numba"


def private_tmp_cache_dir() -> Path:
    """The last resort: a directory of this user's own under the system temp directory."""
    return Path(tempfile.gettempdir()) / f"soft_dosmc_ros-{os.getuid()}" / "numba"


def _core_dirs() -> list[Path]:
    return sorted({p.parent for p in _CORE_DIR.rglob("*.py")})


def _in_tree_writable() -> bool:
    """True when numba can write ``__pycache__`` beside every source directory of the core."""
    for d in _core_dirs():
        pycache = d / "__pycache__"
        target = pycache if pycache.is_dir() else d
        if not os.access(target, os.W_OK | os.X_OK):
            return False
    return True


def _usable(path: Path) -> bool:
    """Create ``path`` (mode 0700) if needed and prove a file can be written in it."""
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
        return True
    except OSError:
        return False


def _private(path: Path) -> bool:
    """``path``'s parent under a shared temp dir is ours alone: a directory (not a link) owned
    by this user and writable by nobody else (anyone who can write a cache can run code in
    the processes that load it)."""
    parent = path.parent
    try:
        parent.mkdir(mode=0o700, exist_ok=True)
        st = os.lstat(parent)
    except OSError:
        return False
    return (stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid()
            and not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH))


def _choose_cache_dir() -> tuple[str, str | None]:
    """``(source, directory)``: where the cache goes (see the module doc); ``directory`` is
    ``None`` for in-tree and for disabled."""
    explicit = os.environ.get("NUMBA_CACHE_DIR")
    if explicit:
        return "NUMBA_CACHE_DIR", explicit
    if _in_tree_writable():
        return "in-tree", None
    home = default_cache_dir()
    if _usable(home):
        os.environ["NUMBA_CACHE_DIR"] = str(home)
        return "XDG_CACHE_HOME", str(home)
    tmp = private_tmp_cache_dir()
    if _private(tmp) and _usable(tmp):
        os.environ["NUMBA_CACHE_DIR"] = str(tmp)
        return "tmp", str(tmp)
    return "disabled", None


CACHE_SOURCE, _CACHE_DIR = _choose_cache_dir()
"""Why the cache is where it is: ``NUMBA_CACHE_DIR``, ``in-tree``, ``XDG_CACHE_HOME``,
``tmp`` or ``disabled``."""


@functools.lru_cache(maxsize=1)
def _numba():
    """numba, imported on first use with the cache directory chosen above."""
    import numba
    from numba.core import config

    if _CACHE_DIR is not None:
        # numba reads NUMBA_CACHE_DIR when it is first imported; if something imported it
        # before this module, the environment alone would come too late.
        config.CACHE_DIR = _CACHE_DIR
    return numba


@functools.lru_cache(maxsize=1)
def prepare() -> None:
    """Initialise numba's CPU target now (its registries of typing and lowering, the BLAS
    check): numba does it on the first call of any kernel, compiled or loaded from the cache,
    and that costs 0.5-0.7 s here. :func:`kernel` calls this once, so a process pays it while
    it imports the core (a node: before it reports READY), not on its first tick, which
    would otherwise miss a lockstep plant's 1 s answer timeout."""
    _numba()
    from numba.core.registry import cpu_target

    cpu_target.target_context.refresh()


def __getattr__(name: str):
    if name == "prange":
        return _numba().prange
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def cache_root() -> Path | None:
    """The directory the kernels' cache goes to, ``None`` when it is in-tree or disabled."""
    return Path(_CACHE_DIR) if _CACHE_DIR is not None else None


def _resolve(package: list[str], module: str | None, level: int, names) -> list[Path]:
    """Files of ``core/`` that one import statement of a module in ``package`` names."""
    if level:
        base = package[:len(package) - level + 1]
        parts = base + (module.split(".") if module else [])
    elif module and (module + ".").startswith("soft_dosmc_ros.core."):
        parts = module.split(".")[2:]
    elif module == "soft_dosmc_ros.core":
        parts = []
    else:
        return []
    found = []
    stems = [parts] + [parts + [name] for name in names]   # `from .pkg import submodule`
    for stem in stems:
        for candidate in (_CORE_DIR.joinpath(*stem).with_suffix(".py") if stem else None,
                          _CORE_DIR.joinpath(*stem, "__init__.py")):
            if candidate is not None and candidate.is_file():
                found.append(candidate.resolve())
    for depth in range(len(parts)):       # importing a.b.c runs a/__init__ and a/b/__init__
        init = _CORE_DIR.joinpath(*parts[:depth], "__init__.py")
        if init.is_file():
            found.append(init.resolve())
    return found


#: ``from .x import (a, b)`` / ``import a.b as c, d`` anywhere in a file (a regular expression,
#: not ``ast``: parsing every imported file cost 0.4 s of each process's start-up; a false
#: match in a string only adds a dependency, which is the safe side)
_IMPORT_RE = re.compile(r"^[ \t]*(?:from[ \t]+(\.*)([\w.]*)[ \t]+import[ \t]+(\([^)]*\)|[^\n#;]*)"
                        r"|import[ \t]+([^\n#;]*))", re.M)


def _names(text: str) -> list[str]:
    """``"(a, b as c,  # note\n d)"`` -> ``["a", "b", "d"]``."""
    text = re.sub(r"#[^\n]*", "", text).replace("\\\n", " ").strip("() \t\n")
    return [part.split()[0] for part in text.split(",") if part.split()]


def _imports_in(text: str, package: list[str]) -> tuple[Path, ...]:
    """The ``core/`` files that source ``text`` of a module in ``package`` (its path in
    ``core/``, e.g. ``["model"]``; an ``__init__`` is in its own package) imports."""
    found: list[Path] = []
    for dots, module, names, plain in _IMPORT_RE.findall(text):
        if plain:
            for name in _names(plain):
                found += _resolve(package, name, 0, [])
        elif dots or module:
            found += _resolve(package, module or None, len(dots), _names(names))
    return tuple(dict.fromkeys(found))


@functools.lru_cache(maxsize=None)
def _imports_of(path: Path) -> tuple[Path, ...]:
    """The ``core/`` files that ``path`` imports (anywhere in it, lazily or not)."""
    return _imports_in(path.read_text(encoding="utf-8"),
                       list(path.relative_to(_CORE_DIR).parent.parts))


@functools.lru_cache(maxsize=None)
def source_digest(py_file: str) -> str:
    """SHA-256 over the contents of ``py_file`` and of every ``core/`` file it imports,
    transitively (statically, from the import statements): everything the kernels of that
    file can reach, hence freeze into their machine code. This module is left out: what of
    it shapes the machine code is the options passed to numba, which are in the stamp
    themselves (:class:`_CoreFunctionCache`)."""
    start = Path(py_file).resolve()
    seen: dict[Path, None] = {}
    todo = [start]
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen[path] = None
        try:
            if path.is_relative_to(_CORE_DIR):
                todo.extend(p for p in _imports_of(path) if p != _THIS_FILE)
        except (OSError, SyntaxError, ValueError):
            pass
    digest = hashlib.sha256()
    for path in sorted(seen):
        try:
            name, data = path.relative_to(_CORE_DIR).as_posix(), path.read_bytes()
        except (OSError, ValueError):
            name, data = str(path), b""
        digest.update(name.encode() + b"\0" + data + b"\0")
    return digest.hexdigest()


@functools.lru_cache(maxsize=1)
def _cache_class():
    from numba.core.caching import FunctionCache

    class CoreFunctionCache(FunctionCache):
        """numba's function cache with :func:`source_digest` and the compile options in the
        source stamp (module doc): numba's own index key has neither."""

        def __init__(self, py_func, options: dict):
            super().__init__(py_func)
            cache_file = self._cache_file
            cache_file._source_stamp = (cache_file._source_stamp,
                                        source_digest(inspect.getfile(py_func)),
                                        tuple(sorted((k, repr(v)) for k, v in options.items())))

        def fresh_entries(self) -> int:
            """Signatures of this kernel in its on-disk index that match the sources."""
            return len(self._cache_file._load_index())

    return CoreFunctionCache


_warned_no_cache = False


def _attach_cache(dispatcher, py_func, options: dict) -> None:
    global _warned_no_cache
    if CACHE_SOURCE == "disabled":
        reason = "no writable cache directory (in-tree, XDG_CACHE_HOME, ~/.cache or tmp)"
    else:
        try:
            dispatcher._cache = _cache_class()(py_func, options)
            return
        except AttributeError as err:             # numba's cache internals moved
            dispatcher.enable_caching()
            if _warned_no_cache:
                return
            _warned_no_cache = True
            warnings.warn(f"soft_dosmc_ros: numba {_numba().__version__} caches kernels without "
                          f"the core's dependency digest ({err}): after changing a kernel that "
                          f"others call from another file, remove the cache "
                          f"({describe_cache()})", RuntimeWarning, stacklevel=3)
            return
        except (RuntimeError, OSError) as err:    # numba: "no locator available"
            reason = str(err)
    if not _warned_no_cache:
        _warned_no_cache = True
        warnings.warn(f"soft_dosmc_ros: numba kernels are not cached ({reason}); every "
                      f"process compiles them again. Set NUMBA_CACHE_DIR to a writable "
                      f"directory.", RuntimeWarning, stacklevel=3)


#: qualified name -> dispatcher of every kernel declared with :func:`kernel`.
KERNELS: dict[str, object] = {}


def kernel(fn=None, *, parallel: bool = False, inline: bool = False,
           allocates: bool = True):
    """Compile ``fn`` with numba in nopython mode, cached on disk (see the module doc).

    ``parallel=True`` allows ``numba.prange`` loops (the batch entry points). ``inline=True``
    inlines a small helper into every kernel that calls it (numba IR inlining: no call and no
    reference counting of the arrays passed, which otherwise costs more than a 3x4 product).

    ``allocates=False`` compiles a kernel that creates no array (it only reads and writes the
    arrays it is given, and slices them) without numba's runtime (NRT): numba otherwise
    increments and decrements, atomically, the reference count of every array argument (each
    array of a tuple argument too) on entry and exit, and of every slice, which cost about a
    fifth of a model evaluation in the plant's hot loop. Such a kernel may be called from any
    other kernel or from Python; one that allocates after all fails to compile (numba's
    error names the allocation)."""
    def wrap(f):
        options = {"nogil": True, "parallel": parallel,
                   "inline": "always" if inline else "never"}
        if not allocates:
            options["_nrt"] = False
        prepare()
        dispatcher = _numba().njit(**options)(f)
        _attach_cache(dispatcher, f, options)
        KERNELS[f"{f.__module__}.{f.__qualname__}"] = dispatcher
        return dispatcher
    return wrap(fn) if fn is not None else wrap



@dataclass(frozen=True)
class KernelState:
    """What one kernel looks like in this process (:func:`kernel_states`)."""

    name: str
    signatures: int        #: compiled or loaded in this process
    nopython: int          #: of which nopython-mode (all of them, with njit)
    cache_hits: int        #: signatures loaded from the on-disk cache by this process
    cache_misses: int      #: signatures this process compiled (and wrote to the cache)
    on_disk: int           #: fresh signatures in the on-disk cache (-1: no cache)
    cache_path: str | None
    inline: bool = False   #: declared ``inline=True``: compiled inside each caller only

    @property
    def status(self) -> str:
        """``compiled``, ``loaded``, ``cached`` (only on disk, linked into callers),
        ``inlined`` (an ``inline=True`` helper never called from Python) or ``unused``."""
        if self.signatures:
            return "compiled" if self.cache_misses else "loaded"
        if self.on_disk > 0:
            return "cached"
        return "inlined" if self.inline else "unused"


def kernel_states() -> list[KernelState]:
    """One :class:`KernelState` per kernel in :data:`KERNELS`, sorted by name."""
    states = []
    for name, disp in sorted(KERNELS.items()):
        stats = disp.stats
        cache = disp._cache
        on_disk = cache.fresh_entries() if hasattr(cache, "fresh_entries") else -1
        states.append(KernelState(
            name=name, signatures=len(disp.signatures),
            nopython=len(disp.nopython_signatures),
            cache_hits=sum(stats.cache_hits.values()),
            cache_misses=sum(stats.cache_misses.values()),
            on_disk=on_disk, cache_path=stats.cache_path,
            inline=disp.targetoptions.get("inline") == "always"))
    return states


class CompileClock:
    """Seconds of compilation per kernel while active (``with CompileClock() as clock``),
    *exclusive* of the kernels compiled inside it (a caller compiles its callees during its
    own type inference): ``clock.seconds`` maps :data:`KERNELS` names to seconds. Helpers
    declared ``inline=True`` have no compilation of their own; their cost is their callers'."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._stack: list[list] = []
        self._listener = None

    def __enter__(self) -> "CompileClock":
        from numba.core import event

        clock = self

        class _Listener(event.Listener):
            def on_start(self, ev):
                disp = ev.data.get("dispatcher")
                fn = getattr(disp, "py_func", None)
                name = f"{fn.__module__}.{fn.__qualname__}" if fn is not None else "?"
                clock._stack.append([name, time.perf_counter(), 0.0])

            def on_end(self, ev):
                if not clock._stack:
                    return
                name, t0, inner = clock._stack.pop()
                took = time.perf_counter() - t0
                clock.seconds[name] = clock.seconds.get(name, 0.0) + took - inner
                if clock._stack:
                    clock._stack[-1][2] += took

        _numba()
        self._listener = _Listener()
        event.register("numba:compile", self._listener)
        return self

    def __exit__(self, *exc) -> None:
        from numba.core import event

        event.unregister("numba:compile", self._listener)


def describe_cache() -> str:
    """One line: where the cache is and why (for the warm-up and the logs)."""
    where = {"in-tree": f"beside the sources ({_CORE_DIR}/**/__pycache__)",
             "disabled": "nowhere (no writable directory: every process compiles)"}
    text = where.get(CACHE_SOURCE, str(_CACHE_DIR))
    return (f"numba {_numba().__version__} cache: {text} [{CACHE_SOURCE}], "
            f"python {sys.version.split()[0]}")


# ----------------------------------------------------------------------------- warm marker
#: ``warm_marker()`` files start with this; older ones are removed when a new one is written.
MARKER_PREFIX = "soft_dosmc_ros-warm-"


@functools.lru_cache(maxsize=1)
def fingerprint() -> str:
    """What the cache's contents depend on, short of numba's own checks: every file of
    ``core/``, the numba and Python versions, and the machine (a home directory shared over
    NFS by hosts with other CPUs holds no machine code for this one)."""
    from importlib import metadata

    digest = hashlib.sha256()
    for path in sorted(_CORE_DIR.rglob("*.py")):
        digest.update(path.relative_to(_CORE_DIR).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    try:
        numba_version = metadata.version("numba")
    except metadata.PackageNotFoundError:
        numba_version = "?"
    host = os.uname()
    digest.update(f"{numba_version}|{sys.version}|{host.nodename}|{host.machine}".encode())
    return digest.hexdigest()


def warm_marker() -> Path | None:
    """The file in which ``soft-dosmc warmup`` lists what it warmed for the current sources
    (one key per line); ``None`` when there is no cache."""
    if CACHE_SOURCE == "disabled":
        return None
    root = cache_root() or (_CORE_DIR / "__pycache__")
    return root / f"{MARKER_PREFIX}{fingerprint()[:24]}"


def warmed_keys() -> set[str]:
    marker = warm_marker()
    try:
        return set(marker.read_text(encoding="utf-8").split()) if marker else set()
    except OSError:
        return set()


def mark_warm(keys) -> None:
    """Record ``keys`` in :func:`warm_marker` (and drop markers of older sources)."""
    marker = warm_marker()
    if marker is None:
        return
    try:
        marker.parent.mkdir(parents=True, exist_ok=True)
        for old in marker.parent.glob(MARKER_PREFIX + "*"):
            if old != marker:
                old.unlink(missing_ok=True)
        with open(marker, "a", encoding="utf-8") as handle:
            handle.write("".join(f"{key}\n" for key in keys))
    except OSError:
        pass
