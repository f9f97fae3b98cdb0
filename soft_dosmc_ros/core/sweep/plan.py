"""A sweep plan: which parameters of a scenario vary, how, and what every sample draws.

Keys are the dotted names of the parameter file without ``ros__parameters``: a first part
that names a node section (``sim_plant_node.plant.scale.mass``, ``controller_node.dosmc.kappa1``)
addresses that section, anything else the shared ``/**`` section (``scenario.duration_s``,
``/**.scenario.duration_s``). ``KEY[i]`` addresses element ``i`` of a list. A spec on a list
without an index sets every element to the drawn value (``rel``: multiplies every element by
the drawn factor). A key must be in the file or be an optional key the loaders know
(:func:`optional_default`); ``observer_node.observer.scale`` is one more, derived key: the
observer (4) is homogeneous, so ``c`` multiplies ``k1`` by ``sqrt(c)`` and ``k2`` by ``c``.

Samples. With no ``grid`` spec, sample ``i`` (``0 <= i < samples``) is replicate ``i``. Grid
specs combine as a Cartesian product (the first grid key varies slowest), and every grid
point is run ``samples`` times: sample ``i`` is grid point ``i // samples``, replicate
``i % samples``. A random spec's value for replicate ``r`` comes from its own generator,
``numpy.random.default_rng([seed, r, crc32(key)])``: it depends only on the sweep's seed, the
replicate and the key (not on the other keys, their order or the worker that runs it), and
every grid point sees the same random plants. The run's own noise seed (mocap, regulator)
is ``SeedSequence([seed, r])``'s first word, unless ``scenario.seed`` is itself varied. All
controllers run on the same sample (paired comparison).
"""
from __future__ import annotations

import copy
import math
import re
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ConfigError
from .spec import Spec, parse_spec

OBSERVER_SCALE = ("observer_node", ("observer", "scale"))
_SHARED = "/**"
_NODE_SECTIONS = ("ik_node", "observer_node", "controller_node", "pressure_node",
                  "reference_node", "sim_plant_node")
_INDEX = re.compile(r"^(.*)\[(\d+)\]$")
_NOISE_SEED = ("/**", ("scenario", "seed"))


@dataclass(frozen=True)
class Variation:
    """One varied key, resolved against the scenario document: the document ``section``
    (``"/**"`` or a node name), the ``path`` inside its ``ros__parameters``, an optional list
    ``index``, the file's value (or the loader's default) ``base``, and where it was given
    (``source``: ``"--vary"`` or ``"sweep.vary"``) for messages."""

    key: str
    spec: Spec
    section: str
    path: tuple[str, ...]
    index: int | None
    base: Any
    source: str

    @property
    def where(self) -> str:
        return f"{self.source} {self.key}={self.spec.text}"

    @property
    def address(self) -> tuple[str, tuple[str, ...]]:
        return self.section, self.path

    def applied(self, drawn: Any) -> Any:
        """The value this variation writes for a drawn value (module doc)."""
        base = self.base
        if self.index is not None:
            base = base[self.index]
        if isinstance(base, list):
            if self.spec.relative:
                return [float(b) * drawn for b in base]
            return [drawn] * len(base)
        return float(base) * drawn if self.spec.relative else drawn

    def recorded(self, drawn: Any) -> Any:
        """What ``samples.csv`` shows for this key: the value written for a scalar (or list
        element), the drawn value (a ``rel`` factor) for a whole list."""
        value = self.applied(drawn)
        return drawn if isinstance(value, list) else value


def optional_default(section: str, path: tuple[str, ...], n_model: int, n_arm: int):
    """The value a loader uses for a key the file leaves out, or ``None`` for a key no loader
    reads. ``n_model``: coordinates of the controlled model (per-coordinate gains), ``n_arm``:
    of the whole arm (``plant.initial_q``)."""
    from ..actuation.regulator import PARAMS as REGULATOR
    from ..control.dosmc import PARAMS as DOSMC
    from ..control.gc_pid import PARAMS as GC_PID
    from ..control.ismc import PARAMS as ISMC
    from ..observer import PARAMS as OBSERVER
    from ..simulation.mocap import PARAMS as MOCAP
    from ..simulation.scenario import PLANT_SCALE_KEYS

    def from_table(table, name):
        for spec in table:
            if spec.name == name:
                if spec.kind == "vector":
                    return [float(spec.default)] * n_model
                return spec.default
        return None

    if (section, path) == OBSERVER_SCALE:
        return 1.0
    if section == "sim_plant_node" and len(path) == 3 and path[0] == "plant":
        if path[1] == "scale" and path[2] in PLANT_SCALE_KEYS:
            return 1.0
        if path[1] == "regulator":
            return from_table(REGULATOR, path[2])
        if path[1] == "mocap":
            return from_table(MOCAP, path[2])
    if section == "sim_plant_node" and path == ("plant", "initial_q"):
        return [0.0] * n_arm
    if section == "sim_plant_node" and path == ("plant", "disturbance_scale"):
        return 1.0
    if section == "controller_node" and len(path) == 2:
        table = {"dosmc": DOSMC, "gc_pid": GC_PID, "ismc": ISMC}.get(path[0])
        return None if table is None else from_table(table, path[1])
    if section == "observer_node" and len(path) == 2 and path[0] == "observer":
        return from_table(OBSERVER, path[1])
    return None


def _params(document: dict, section: str) -> dict | None:
    entry = document.get(section)
    if entry is None and section != _SHARED:
        entry = document.get("/" + section)
    if isinstance(entry, dict) and isinstance(entry.get("ros__parameters"), dict):
        return entry["ros__parameters"]
    return None


def resolve(document: dict, key: str, spec: Spec, *, source: str, n_model: int,
            n_arm: int) -> Variation:
    """Place ``key`` in the scenario ``document`` (module doc); ConfigError naming the key
    and spec when it is not there and no loader knows it."""
    where = f"{source} {key}={spec.text}"
    name, index = key.strip(), None
    match = _INDEX.match(name)
    if match:
        name, index = match.group(1), int(match.group(2))
    parts = name.split(".")
    if any(not p for p in parts):
        raise ConfigError(f"{where}: expected a dotted parameter name, got {key!r}")
    if parts[0] == _SHARED or parts[0] in _NODE_SECTIONS or _params(document, parts[0]) is not None:
        section, path = parts[0], tuple(parts[1:])
    else:
        section, path = _SHARED, tuple(parts)
    if not path:
        raise ConfigError(f"{where}: {parts[0]!r} is a whole section; name a parameter in it")
    value: Any = _params(document, section)
    for part in path:
        if not isinstance(value, dict) or part not in value:
            value = None
            break
        value = value[part]
    if value is None:
        value = optional_default(section, path, n_model, n_arm)
        if value is None:
            raise ConfigError(f"{where}: {section}: {'.'.join(path)} is neither in the scenario "
                              f"file nor a parameter the loaders know")
    if isinstance(value, dict):
        raise ConfigError(f"{where}: {'.'.join(path)} is a group of parameters, not a value")
    if index is not None:
        if not isinstance(value, list) or not index < len(value):
            raise ConfigError(f"{where}: [{index}] needs a list of more than {index} values, "
                              f"the file has {value!r}")
    if spec.relative:
        items = value if isinstance(value, list) and index is None else \
            [value[index] if index is not None else value]
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in items):
            raise ConfigError(f"{where}: rel() needs a number in the file, got {value!r}")
    if (section, path) == OBSERVER_SCALE and spec.kind != "rel":
        for probe in spec.probes():
            if isinstance(probe, bool) or not isinstance(probe, (int, float)) or not probe > 0:
                raise ConfigError(f"{where}: the observer scale must be a positive number, "
                                  f"got {probe!r}")
    return Variation(key.strip(), spec, section, path, index, copy.deepcopy(value), source)


def _key_stream(key: str) -> int:
    return zlib.crc32(key.encode("utf-8"))


@dataclass(frozen=True)
class SweepPlan:
    """What a sweep runs (module doc): ``variations`` in the order given, ``samples`` random
    replicates per grid point, the ``seed`` of every draw, the ``controllers`` of every
    sample. ``total`` samples are numbered ``0 .. total - 1``."""

    variations: tuple[Variation, ...]
    samples: int
    seed: int
    controllers: tuple[str, ...]
    grid: tuple[tuple[float, ...], ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "grid", tuple(tuple(v.spec.grid_points())
                                               for v in self.variations if v.spec.is_grid))

    @property
    def grid_variations(self) -> tuple[Variation, ...]:
        return tuple(v for v in self.variations if v.spec.is_grid)

    @property
    def grid_size(self) -> int:
        return int(np.prod([len(points) for points in self.grid])) if self.grid else 1

    @property
    def total(self) -> int:
        return self.samples * self.grid_size

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(v.key for v in self.variations)

    @property
    def reseeds_noise(self) -> bool:
        return not any(v.address == _NOISE_SEED for v in self.variations)

    def replicate(self, index: int) -> int:
        return int(index) % self.samples

    def grid_index(self, index: int) -> tuple[int, ...]:
        if not self.grid:
            return ()
        return tuple(int(i) for i in np.unravel_index(int(index) // self.samples,
                                                      [len(p) for p in self.grid]))

    def noise_seed(self, index: int) -> int | None:
        """The run's ``scenario.seed`` for sample ``index`` (None: the file's, or a varied one)."""
        if not self.reseeds_noise:
            return None
        return int(np.random.SeedSequence([self.seed, self.replicate(index)]).generate_state(1)[0])

    def draws(self, index: int) -> tuple:
        """The drawn value of every variation for sample ``index`` (a ``rel`` factor for a
        ``rel`` spec), in the order of :attr:`variations`."""
        if not 0 <= index < self.total:
            raise IndexError(f"sample index: expected 0 <= index < {self.total}, got {index}")
        replicate, point = self.replicate(index), iter(self.grid_index(index))
        out = []
        for var in self.variations:
            if var.spec.is_grid:
                grid_pos = self.grid_variations.index(var)
                out.append(self.grid[grid_pos][next(point)])
            else:
                rng = np.random.default_rng([self.seed, replicate, _key_stream(var.key)])
                out.append(var.spec.draw(rng))
        return tuple(out)

    def recorded(self, index: int) -> tuple:
        """What ``samples.csv`` shows for every key of sample ``index``."""
        return tuple(v.recorded(d) for v, d in zip(self.variations, self.draws(index)))

    def document(self, base: dict, index: int) -> dict:
        """The scenario document of sample ``index``: ``base`` with its draws applied."""
        pairs = list(zip(self.variations, self.draws(index)))
        seed = self.noise_seed(index)
        return apply_overrides(base, pairs, noise_seed=seed)

    def record(self) -> dict:
        """The plan as plain data (``sweep.json``; ``--resume`` refuses a different one)."""
        return {"samples": self.samples, "seed": self.seed, "total": self.total,
                "controllers": list(self.controllers),
                "vary": {v.key: v.spec.text for v in self.variations},
                "grid": [v.key for v in self.grid_variations]}


def _set(document: dict, section: str, path: tuple[str, ...], value: Any) -> None:
    entry = document.get(section)
    if entry is None and section != _SHARED and ("/" + section) in document:
        section = "/" + section
        entry = document[section]
    if not isinstance(entry, dict):
        entry = document[section] = {}
    node = entry.get("ros__parameters")
    if not isinstance(node, dict):
        node = entry["ros__parameters"] = {}
    for part in path[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = node[part] = {}
        node = child
    node[path[-1]] = value


def _get(document: dict, section: str, path: tuple[str, ...]) -> Any:
    value: Any = _params(document, section)
    for part in path:
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def apply_overrides(base: dict, pairs, *, noise_seed: int | None = None) -> dict:
    """A deep copy of the scenario document ``base`` with ``(variation, drawn)`` pairs applied
    (the observer scale last, on the gains as the other overrides left them)."""
    document = copy.deepcopy(base)
    scale = None
    for var, drawn in pairs:
        if var.address == OBSERVER_SCALE:
            scale = var.applied(drawn)
            continue
        value = var.applied(drawn)
        if var.index is not None:
            current = _get(document, var.section, var.path)
            items = list(current if isinstance(current, list) else var.base)
            items[var.index] = value
            value = items
        _set(document, var.section, var.path, value)
    if noise_seed is not None:
        _set(document, _NOISE_SEED[0], _NOISE_SEED[1], int(noise_seed))
    if scale is not None:
        _scale_observer(document, float(scale))
    return document


def _scale_observer(document: dict, c: float) -> None:
    from ..observer import PARAMS
    defaults = {spec.name: spec.default for spec in PARAMS}
    for name, factor in (("k1", math.sqrt(c)), ("k2", c)):
        current = _get(document, "observer_node", ("observer", name))
        if current is None:
            current = defaults[name]
        if isinstance(current, list):
            value: Any = [float(v) * factor for v in current]
        else:
            value = float(current) * factor
        _set(document, "observer_node", ("observer", name), value)


def build_plan(document: dict, vary: dict, *, samples: int | None, seed: int,
               controllers, sources: dict | None = None) -> SweepPlan:
    """Parse and resolve every ``key -> spec text`` of ``vary`` against the scenario
    ``document`` (ConfigError naming the first bad key or spec). ``sources`` maps a key to
    where it was given (default ``"--vary"``). ``samples`` None: 1 with grid specs only, else
    an error (a random spec needs a sample count)."""
    from ..simulation.scenario import load_scenario
    sources = sources or {}
    scenario = load_scenario(document)
    n_model, n_arm = scenario.controlled.n, scenario.arm.n
    variations = []
    for key, text in vary.items():
        source = sources.get(key, "--vary")
        spec = parse_spec(text, where=f"{source} {key}")
        variations.append(resolve(document, key, spec, source=source, n_model=n_model,
                                  n_arm=n_arm))
    addresses = [(v.address, v.index) for v in variations]
    for i, address in enumerate(addresses):
        if address in addresses[:i]:
            raise ConfigError(f"{variations[i].where}: the same parameter as "
                              f"{variations[addresses.index(address)].key!r}")
    if samples is None:
        if any(not v.spec.is_grid for v in variations):
            raise ConfigError("samples: a random spec needs a sample count (--samples N or "
                              "sweep.samples)")
        samples = 1
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ConfigError(f"samples: expected a positive integer, got {samples!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed: expected a non-negative integer, got {seed!r}")
    return SweepPlan(tuple(variations), int(samples), int(seed), tuple(controllers))


def check_plan(plan: SweepPlan, base: dict) -> None:
    """Try every probe value of every spec (:meth:`Spec.probes`) on the scenario before any
    run: the loaders, the plant and every controller's gains must accept it. Raises
    ConfigError naming the key and spec."""
    from ..simulation.closed_loop import ControlStack, make_plant
    from ..simulation.mocap import MocapEmulator
    from ..simulation.scenario import load_scenario

    def trial(pairs) -> None:
        document = apply_overrides(base, pairs, noise_seed=0)
        scenario = load_scenario(document)
        plant = make_plant(scenario)
        MocapEmulator(plant.arm, scenario.plant.mocap)
        for controller in plan.controllers:
            ControlStack(scenario, controller)

    errors = (ConfigError, ValueError, TypeError)
    for var in plan.variations:              # one key at a time: the error names its culprit
        for probe in var.spec.probes():
            try:
                trial([(var, probe)])
            except errors as err:
                raise ConfigError(f"{var.where}: the scenario refuses the value {probe!r}: "
                                  f"{err}") from None
    firsts = [(v, v.spec.probes()[0]) for v in plan.variations]
    try:
        trial(firsts)
    except errors as err:
        values = ", ".join(f"{v.key}={p!r}" for v, p in firsts)
        raise ConfigError(f"sweep: the scenario refuses the specs' first values together "
                          f"({values}): {err}") from None
