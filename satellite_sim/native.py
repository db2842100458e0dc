"""The native core of offline runs: the split plant, the base-state estimator and the control step in C++.

:class:`NativeSplitPlant` has the interface of :class:`~satellite_sim.plant.SplitPlant` (``step``,
``joint_state``, ``odometry``, ``true_state``, ``q``, ``v``, ``t``, ``satellite_tick``, ``command_base``,
``base_wrench``) and follows its arithmetic operation for operation (``satellite_sim/native/split_core.cpp``
names the Python method each function follows; ``test/test_native_plant.py`` checks the trajectories agree).
It covers the offline plant with no message latency, which is what :func:`satellite_sim.experiment.run_offline`,
sweeps and ``bench/plant.py`` run; a latency (and the nodes, which run the two parts in two processes) use the
Python parts. The measurement noise is drawn here, in Python, from the same generators and in the same order
as the Python parts draw it, 1000 draws at a time; the core adds it to what it measures. The step releases
the GIL while it runs: plants in several threads (a sweep) step in parallel; one plant is not to be stepped from
two threads at once.

:class:`NativeBaseStateEstimator` is :class:`~space_robot_control.estimation.BaseStateEstimator`
(``native/estimator_core.hpp``; its inputs checked here, with the same errors), and :class:`NativeControlStep`
is ``robot.state(q, v)`` with ``WorkspaceFixationController.compute`` in one call (``native/control_core.hpp``;
the controller object keeps its strategy, gains, targets and counters). :func:`make_split_plant`,
:func:`make_estimator` and :func:`make_control_step` choose them where they can be had.

The C++ is one library, compiled against the Pinocchio that ``pin`` installed (its headers and
``libpinocchio_default``; the Eigen headers come from ``cmeel-eigen``) the first time it is needed, with the
machine's ``g++``, and kept in a cache keyed by the sources, the flags and the Pinocchio version:
``$SPACE_ROBOT_NATIVE_CACHE``, else ``$XDG_CACHE_HOME/space_robot_control/native``, else
``~/.cache/space_robot_control/native``. The compile takes about three minutes of one core here
(``space-robot build-native`` does it ahead). Concurrent first uses wait for one compile (a file lock). With
``backend="auto"`` the factories fall back to the Python parts, saying why once, when there is no compiler or
the compile fails; ``SPACE_ROBOT_NATIVE=0`` turns the native parts off.
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import importlib.machinery
import importlib.util
import logging
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import TypeVar

import numpy as np
import pinocchio as pin

from satellite_sim.effects import FacilityEffects
from satellite_sim.plant import (
    BaseOdometry,
    JointStateMeasurement,
    SplitPlant,
    _check_vec,
    initial_momentum,
    steps_per_satellite_step,
)
from space_robot_control.control import ControlOutput, WorkspaceFixationController
from space_robot_control.damping import EndEffectorModes
from space_robot_control.estimation import (
    BaseStateEstimator,
    check_base_sample,
    check_joint_sample,
    check_wrench,
)
from space_robot_control.model import SpaceRobotModel, SpaceRobotState

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("native") / "split_core.cpp"
HEADERS = tuple(SOURCE.with_name(name) for name in ("control_core.hpp", "estimator_core.hpp", "loop_core.hpp"))
"""Included by ``SOURCE``: part of the cache key."""
INTERFACE_VERSION = 7
"""Of the C interface (``sp_version()``)."""
DEFINES = ("BOOST_MPL_LIMIT_LIST_SIZE=30", "BOOST_MPL_LIMIT_VECTOR_SIZE=30", "BOOST_MPL_CFG_NO_PREPROCESSED_HEADERS",
           "BOOST_FUSION_INVOKE_MAX_ARITY=12", "PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION", "NDEBUG")
"""The compile definitions ``libpinocchio_default`` was built with (its CMake config's
``INTERFACE_COMPILE_DEFINITIONS``): the Boost variant of the joint models must have the library's layout."""
CXXFLAGS = ("-O2", "-std=c++17", "-shared", "-fPIC", "-w")
"""No ``-march=native``: Eigen's alignment must match the library's (built for baseline x86-64)."""
NOISE_BATCH = 1000
"""Measurement noise draws made at once (each generator's stream is the same as drawn one at a time)."""
_JOINT_TYPES = {"JointModelFreeFlyer": 0, "JointModelRX": 1, "JointModelRY": 2, "JointModelRZ": 3,
                "JointModelRevoluteUnaligned": 4}


class NativeUnavailableError(RuntimeError):
    """The native plant cannot be had here (no compiler, a compile error, a model it does not cover)."""


# ---------------------------------------------------------------------------------------------------------- build
def pinocchio_prefix() -> Path:
    """The install prefix of the ``pin`` wheel (``.../site-packages/cmeel.prefix``): its headers and libraries."""
    return Path(pin.__file__).resolve().parents[4]


def cache_dir() -> Path:
    """Where compiled cores are kept (see the module docstring)."""
    env = os.environ.get("SPACE_ROBOT_NATIVE_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "space_robot_control" / "native"


def compile_command(out: Path) -> list[str]:
    """The ``g++`` command that builds the core into ``out``."""
    prefix = pinocchio_prefix()
    inc, lib = prefix / "include", prefix / "lib"
    return ["g++", *CXXFLAGS, *(f"-D{d}" for d in DEFINES), f"-I{inc}", f"-I{inc / 'eigen3'}",
            f"-I{sysconfig.get_paths()['include']}", str(SOURCE), "-o", str(out), f"-L{lib}", "-lpinocchio_default",
            f"-Wl,-rpath,{lib}"]


def library_path() -> Path:
    """The cached library for this source, these flags and this Pinocchio (it may not exist yet)."""
    key = hashlib.sha256()
    for source in (SOURCE, *HEADERS):
        key.update(source.read_bytes())
    key.update(repr((compile_command(Path("out")), pin.__version__, sys.platform, sys.version)).encode())
    return cache_dir() / f"split_core-{key.hexdigest()[:16]}.so"


def build(verbose: bool = False) -> Path:
    """Compile the core if it is not in the cache; return the library's path. ``NativeUnavailableError`` on failure.

    The compile goes to a temporary file renamed into place, under a file lock: a concurrent process waits for
    it and then finds the library.
    """
    path = library_path()
    if path.is_file():
        return path
    if shutil.which("g++") is None:
        raise NativeUnavailableError("no g++ on PATH")
    inc = pinocchio_prefix() / "include"
    for needed in (inc / "pinocchio" / "algorithm" / "aba.hpp", inc / "eigen3" / "Eigen" / "Core"):
        if not needed.is_file():
            raise NativeUnavailableError(f"header not found: {needed} (is cmeel-eigen installed?)")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.is_file():  # another process built it while this one waited
            return path
        fd, tmp = tempfile.mkstemp(prefix=".build-", suffix=".so", dir=path.parent)
        os.close(fd)
        try:
            cmd = compile_command(Path(tmp))
            if verbose:
                print(" ".join(cmd), file=sys.stderr)
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                tail = "\n".join(proc.stderr.strip().splitlines()[-20:])
                raise NativeUnavailableError(f"g++ failed ({proc.returncode}):\n{tail}")
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    return path


_LIB: ctypes.CDLL | None = None
_MODULE: ModuleType | None = None
_FAILURE: str | None = None
_PATH: Path | None = None  # of the loaded library
CONVERT = -100
"""``split_core.step``'s answer when an input is not a float64 vector of its size (the caller converts)."""
REFUSED = -2
"""``split_core.estimator``'s answer to a base sample its own check refuses (the caller's check refuses it first)."""


def load() -> ctypes.CDLL:
    """The core's library, built if needed (``NativeUnavailableError`` if it cannot be).

    Loaded twice from the one file (the same object in the process): with ctypes for the C interface, and as
    the extension module ``split_core`` for the step's fast entry point (``split_core.step``). A failure is
    remembered: the process does not compile again.
    """
    global _LIB, _MODULE, _FAILURE, _PATH
    if _FAILURE is not None:
        raise NativeUnavailableError(_FAILURE)
    if _LIB is None:
        try:
            _LIB, _MODULE, _PATH = _load()
        except (NativeUnavailableError, OSError, ImportError) as exc:
            _FAILURE = f"{type(exc).__name__}: {exc}" if not isinstance(exc, NativeUnavailableError) else str(exc)
            raise NativeUnavailableError(_FAILURE) from exc
    return _LIB


def _load() -> tuple[ctypes.CDLL, ModuleType, Path]:
    """Build, load and declare the C interface; load the module (see :func:`load`)."""
    path = build()
    lib = ctypes.CDLL(str(path))
    lib.sp_version.restype = ctypes.c_int
    if lib.sp_version() != INTERFACE_VERSION:
        raise NativeUnavailableError(f"interface version {lib.sp_version()}, expected {INTERFACE_VERSION}")
    lib.sp_error.restype = ctypes.c_char_p
    lib.sp_create.restype = ctypes.c_void_p
    lib.sp_create.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    lib.sp_step.restype = ctypes.c_int
    lib.sp_step.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.sp_command.restype = None
    lib.sp_command.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.sp_destroy.restype = None
    lib.sp_destroy.argtypes = [ctypes.c_void_p]
    lib.sp_noise.restype = None
    lib.sp_noise.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                             ctypes.c_void_p, ctypes.c_int, ctypes.c_int]
    lib.sp_noise_refilled.restype = None
    lib.sp_noise_refilled.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.sp_time_calls.restype = None
    lib.sp_time_calls.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p]
    lib.cc_create.restype = ctypes.c_void_p
    lib.cc_create.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p]
    lib.cc_output.restype = ctypes.POINTER(ctypes.c_double)
    lib.cc_output.argtypes = [ctypes.c_void_p]
    lib.cc_output_size.restype = ctypes.c_int
    lib.cc_output_size.argtypes = [ctypes.c_void_p]
    lib.cc_destroy.restype = None
    lib.cc_destroy.argtypes = [ctypes.c_void_p]
    lib.es_create.restype = ctypes.c_void_p
    lib.es_create.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_int, ctypes.c_double]
    lib.es_output.restype = ctypes.POINTER(ctypes.c_double)
    lib.es_output.argtypes = [ctypes.c_void_p]
    lib.es_destroy.restype = None
    lib.es_destroy.argtypes = [ctypes.c_void_p]
    loader = importlib.machinery.ExtensionFileLoader("split_core", str(path))
    spec = importlib.util.spec_from_file_location("split_core", str(path), loader=loader)
    if spec is None:
        raise NativeUnavailableError(f"{path}: not loadable as a Python extension")
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return lib, module, path


def available(build: bool = True) -> tuple[bool, str]:
    """``(True, library path)`` if the native core can be used (building it if needed), else ``(False, why)``.

    ``build=False``: only if it is built already (in the cache, or loaded): a node's start-up does not wait for a
    compile of minutes (``space-robot build-native`` does it ahead).
    """
    if os.environ.get("SPACE_ROBOT_NATIVE", "1") == "0":
        return False, "SPACE_ROBOT_NATIVE=0"
    if not build and _LIB is None and _FAILURE is None and not library_path().is_file():
        return False, "the native core is not built yet (`space-robot build-native` builds it)"
    try:
        load()
    except NativeUnavailableError as exc:
        return False, str(exc)
    return True, str(_PATH)


# ---------------------------------------------------------------------------------------------------------- model
def _model_arrays(robot: SpaceRobotModel) -> tuple[list[int], list[float]]:
    """The joints, inertias, armature and ee frame of ``robot.model`` in ``sp_create``'s layout (no other data)."""
    model = robot.model
    if np.any(model.gravity.vector != 0.0):
        raise NativeUnavailableError("the native plant assumes zero gravity")
    ints: list[int] = []
    reals: list[float] = []
    for i in range(1, model.njoints):
        joint = model.joints[i]
        kind = _JOINT_TYPES.get(joint.shortname())
        if kind is None:
            raise NativeUnavailableError(f"joint {model.names[i]}: type {joint.shortname()} not covered")
        ints += [int(model.parents[i]), kind]
        inertia = model.inertias[i]
        axis = np.asarray(joint.extract().axis) if kind == 4 else np.zeros(3)
        reals += [*pin.SE3ToXYZQUAT(model.jointPlacements[i]), float(inertia.mass), *inertia.lever,
                  *np.asarray(inertia.inertia).ravel(), *axis]
    frame = model.frames[robot.ee_frame_id]
    reals += [*model.armature, *pin.SE3ToXYZQUAT(frame.placement)]
    return [model.njoints, model.nq, model.nv, 0, int(frame.parentJoint)] + [0] * 5 + ints, reals


class _CoreOwner:
    """An object whose state lives in a C++ core (``_handle``, freed with ``_lib.<_DESTROY>``): not copied."""

    _DESTROY = ""
    _handle: int | None
    _lib: ctypes.CDLL

    def __copy__(self) -> _CoreOwner:
        raise TypeError(f"a {type(self).__name__} cannot be copied (its state lives in the C++ core); make another")

    def __deepcopy__(self, memo: dict[int, object]) -> _CoreOwner:
        return self.__copy__()

    def __reduce__(self) -> tuple[object, ...]:
        raise TypeError(f"a {type(self).__name__} cannot be pickled (its state lives in the C++ core)")

    def __del__(self) -> None:
        handle = getattr(self, "_handle", None)
        if handle:
            getattr(self._lib, self._DESTROY)(handle)
            self._handle = None


def _model_buffers(robot: SpaceRobotModel) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_model_arrays` as the arrays ``cc_create`` and ``es_create`` read (int, float64)."""
    ints, reals = _model_arrays(robot)
    return np.array(ints, dtype=np.intc), np.array(reals, dtype=np.float64)


# ---------------------------------------------------------------------------------------------------------- plant
class NativeSplitPlant(_CoreOwner):
    """:class:`~satellite_sim.plant.SplitPlant` (no message latency) with its step in C++; the same interface.

    Build it with :func:`make_split_plant`. ``NativeUnavailableError`` if the core cannot be built or does not cover
    the model.
    """

    _DESTROY = "sp_destroy"

    def __init__(
        self,
        robot: SpaceRobotModel,
        q0: np.ndarray | None = None,
        v0: np.ndarray | None = None,
        effects: FacilityEffects | None = None,
        arm_dt: float = 1e-3,
        satellite_dt: float = 4e-3,
    ) -> None:
        """Start from the full state ``(q0, v0)`` (default: neutral, rest), as :class:`SplitPlant` does."""
        lib = load()
        ratio = steps_per_satellite_step(satellite_dt, arm_dt)
        q0 = robot.neutral() if q0 is None else robot.check_configuration(q0)
        v0 = np.zeros(robot.nv) if v0 is None else robot.check_velocity(v0)
        self.robot = robot
        self.effects = e = effects if effects is not None else FacilityEffects()
        self.ratio = ratio
        self.arm_dt = float(arm_dt)
        self.satellite_dt = float(satellite_dt)
        n, nq, nv = robot.n, robot.nq, robot.nv
        ints, reals = _model_arrays(robot)
        ints[3] = self.ratio
        ints[5] = e.delay_steps("torque_delay", self.arm_dt)
        ints[6] = e.delay_steps("wrench_delay", self.satellite_dt)
        ints[7] = int(e.torque_limit is not None)
        ints[8] = int(e.has_friction)
        ints[9] = int(bool(np.any(e.friction_static > 0.0)))
        lim = np.repeat([np.inf if e.base_force_limit is None else e.base_force_limit,
                         np.inf if e.base_torque_limit is None else e.base_torque_limit], 3)
        tau_max = e.torque_limit if e.torque_limit is not None else np.full(n, np.inf)
        reals = [float(arm_dt), *reals, *tau_max, *(-lim), *lim, *(-e.friction_viscous), *e.friction_damping,
                 float(e.friction_stiffness), *(e.friction_static / e.friction_stiffness),
                 *initial_momentum(robot, q0, v0)]
        sizes = {"q": nq, "v": nv, "z": n, "tau_in": n, "wb_in": 6, "w_in": 6, "tau_applied": n, "impulse": 6,
                 "pose": 7, "h": 6, "twist": 6, "wb": 6, "meas_q": n, "meas_qd": n,
                 "odom": 13}  # BufferLayout of split_core.cpp, in its order
        self._buf = np.zeros(sum(sizes.values()))
        views: dict[str, np.ndarray] = {}
        i = 0
        for name, size in sizes.items():
            views[name] = self._buf[i : i + size]
            i += size
        self._views = views
        views["q"][:] = q0
        views["v"][:] = v0
        self._ints = np.array(ints, dtype=np.intc)
        self._reals = np.array(reals, dtype=np.float64)
        handle = lib.sp_create(self._ints.ctypes.data, self._reals.ctypes.data, self._buf.ctypes.data)
        if not handle:
            raise NativeUnavailableError(f"sp_create: {lib.sp_error().decode()}")
        self._handle = handle
        self._lib = lib
        self._step_fn = lib.sp_step  # (the ctypes entry point: bench/plant.py times the core with it)
        assert _MODULE is not None
        self._py_step = _MODULE.step
        self._tau_in, self._wb_in, self._w_in = views["tau_in"], views["wb_in"], views["w_in"]
        self.steps = 0
        # measurement noise: the Python parts' generators and their sequence (ArmPart._draw_noise: the positions'
        # then the velocities' n values, each only if its noise is on; SatellitePart._draw_noise: 12 values, each
        # scaled by its std), drawn NOISE_BATCH draws at a time into batches the core reads a row per step:
        # normal(0, s, k) is s * standard_normal(k), value for value, and a batch of k rows is the same stream as
        # k draws (test_native_plant.py). The core adds them to what it measures (ArmPart.measure,
        # SatellitePart.odometry).
        on = [std for std in (e.joint_position_noise, e.joint_velocity_noise) if std > 0.0]
        self._joint_rng = e.rng(0)
        self._joint_scale = np.concatenate([np.full(n, std) for std in on]) if on else np.zeros(0)
        self._joint_batch = np.zeros((NOISE_BATCH, self._joint_scale.size))  # (never reallocated: the core reads it)
        self._base_rng = e.rng(1)
        self._odom_std = np.repeat([e.base_position_noise, e.base_attitude_noise, e.base_linear_velocity_noise,
                                    e.base_angular_velocity_noise], 3)
        self._base_batch = np.zeros((NOISE_BATCH, 12))
        joint_on, base_on = bool(on), e.has_base_noise
        if joint_on:
            self._refill(2)
        if base_on:
            self._refill(4)
        lib.sp_noise(handle, self._joint_batch.ctypes.data if joint_on else None, NOISE_BATCH,
                     int(e.joint_position_noise > 0.0), int(e.joint_velocity_noise > 0.0),
                     self._base_batch.ctypes.data if base_on else None, NOISE_BATCH,
                     int(e.base_attitude_noise > 0.0))
        self.odometry: BaseOdometry = self._odometry(0.0)
        """Latest measured base state (``/satellite/odom``), updated every satellite step."""

    def time_calls(self, reps: int = 2000) -> dict[str, float]:
        """Mean wall time (us) of one call of each Pinocchio function the native step makes (``bench/plant.py``)."""
        out = np.zeros(5)
        self._lib.sp_time_calls(self._handle, int(reps), out.ctypes.data)
        return dict(zip(("aba", "crba", "computeFrameJacobian", "integrate", "exp6"), out.tolist(), strict=True))


    # ------------------------------------------------------------------ noise (as ArmPart / SatellitePart)
    def _refill(self, which: int) -> None:
        """Draw the next batch of joint (``which`` 2) or odometry (4) noise, in place (the core holds it)."""
        if which == 2:
            np.multiply(self._joint_rng.standard_normal(self._joint_batch.shape), self._joint_scale,
                        out=self._joint_batch)
        else:
            np.multiply(self._base_rng.standard_normal(self._base_batch.shape), self._odom_std, out=self._base_batch)

    def _odometry(self, t: float) -> BaseOdometry:
        """SatellitePart.odometry (measured by the core)."""
        odom = self._views["odom"]
        return BaseOdometry(t, odom[:3].copy(), odom[3:7].copy(), odom[7:].copy())

    # ------------------------------------------------------------------ SplitPlant's interface
    @property
    def t(self) -> float:
        """Simulated time (s)."""
        return self.steps * self.arm_dt

    @property
    def satellite_tick(self) -> bool:
        """True if the next :meth:`step` latches ``base_wrench`` (``t`` is a multiple of the satellite step)."""
        return self.steps % self.ratio == 0

    @property
    def joint_state(self) -> JointStateMeasurement:
        """Latest measured joint state (``/arm/joint_states``), 1 kHz."""
        views = self._views
        return JointStateMeasurement(self.t, views["meas_q"].copy(), views["meas_qd"].copy(),
                                     views["tau_applied"].copy())

    def true_state(self) -> SpaceRobotState:
        """The true state at ``t`` (the arm's; its base equals the satellite's at each tick)."""
        return self.robot.state(self.q, self.v, check=False)

    @property
    def q(self) -> np.ndarray:
        """True configuration (copy)."""
        return self._views["q"].copy()

    @property
    def v(self) -> np.ndarray:
        """True velocity (copy)."""
        return self._views["v"].copy()

    @property
    def friction_state(self) -> np.ndarray:
        """Bristle deflections ``z`` of the stiction model (rad); a copy."""
        return self._views["z"].copy()

    @property
    def momentum(self) -> np.ndarray:
        """Total momentum ``H = [P; L_O]`` (world axes, about the world origin) at the last tick; a copy."""
        return self._views["h"].copy()

    @property
    def base_wrench(self) -> np.ndarray:
        """The base wrench the satellite applies from its last tick (after delay and saturation); a copy."""
        return self._views["wb"].copy()

    def command_base(self, base_wrench: np.ndarray | None = None) -> None:
        """The satellite's command at a tick after which no step follows (the end of a run)."""
        w = _check_vec(base_wrench, 6, "base_wrench")
        if w is not None:
            self._wb_in[:] = w
        self._lib.sp_command(self._handle, int(w is not None))

    def step(
        self,
        tau: np.ndarray | None = None,
        base_wrench: np.ndarray | None = None,
        contact_wrench: np.ndarray | None = None,
    ) -> None:
        """:meth:`SplitPlant.step`: one arm step (1 ms). Bad input raises ``ValueError`` and changes nothing.

        The inputs go to the core as they are when they are float64 vectors of their size, and the core checks
        their finiteness; anything else goes through ``_check_vec`` first, as in :meth:`SplitPlant.step`.
        """
        advanced = self._py_step(self._handle, tau, base_wrench, contact_wrench)
        if advanced == CONVERT:  # not all float64 vectors of their size: checked and converted as SplitPlant does
            tau = _contiguous(_check_vec(tau, self.robot.n, "tau"))
            contact_wrench = _contiguous(_check_vec(contact_wrench, 6, "contact_wrench"))
            base_wrench = _contiguous(_check_vec(base_wrench, 6, "base_wrench"))
            advanced = self._py_step(self._handle, tau, base_wrench, contact_wrench)
            if advanced == CONVERT:
                raise RuntimeError("split_core.step refused converted inputs")  # (a bug, not bad input)
        if advanced < 0:
            bad = -advanced
            name = "tau" if bad & 1 else "contact_wrench" if bad & 4 else "base_wrench"
            raise ValueError(f"{name} has non-finite entries")
        self.steps += 1
        if advanced & 6:
            self._refilled(advanced)
        if advanced & 1:
            self.odometry = self._odometry(self.t)

    def _refilled(self, advanced: int) -> None:
        """After a step that used up a noise batch (``advanced`` & 6): the next draws, then the measurement."""
        for which in (2, 4):
            if advanced & which:
                self._refill(which)
        self._lib.sp_noise_refilled(self._handle, advanced & 6)

    def _stepped(self, steps: int, advanced: int) -> None:
        """After ``steps`` steps taken by the offline loop's core, the last one answering ``advanced``."""
        before = self.steps
        self.steps += steps
        if advanced & 6:
            self._refilled(advanced)
        last_tick = self.steps - self.steps % self.ratio  # the satellite advances at each multiple of ratio
        if last_tick > before:
            self.odometry = self._odometry(last_tick * self.arm_dt)


def _contiguous(x: np.ndarray | None) -> np.ndarray | None:
    """``x`` (a checked vector or ``None``) as a C-contiguous array, as ``split_core.step`` takes its inputs."""
    return None if x is None else np.ascontiguousarray(x)


_FALLBACK_SAID: set[tuple[str, str]] = set()  # (part, reason) said in the log
_T = TypeVar("_T")


def make_split_plant(
    robot: SpaceRobotModel,
    q0: np.ndarray | None = None,
    v0: np.ndarray | None = None,
    effects: FacilityEffects | None = None,
    arm_dt: float = 1e-3,
    satellite_dt: float = 4e-3,
    latency_ms: float = 0.0,
    backend: str = "auto",
) -> SplitPlant | NativeSplitPlant:
    """The offline split plant of ``backend``.

    ``"native"``: :class:`NativeSplitPlant` (:class:`NativeUnavailableError` if it cannot be had); ``"python"``:
    :class:`SplitPlant`; ``"auto"``: native if it can be had and there is no message latency, else Python (saying
    why, once, in the log).
    """
    if backend not in ("auto", "native", "python"):
        raise ValueError(f"backend must be 'auto', 'native' or 'python', got {backend!r}")
    if backend == "native" or (backend == "auto" and latency_ms == 0.0):
        if latency_ms != 0.0:
            raise NativeUnavailableError("the native plant has no message latency; use backend='python'")
        plant = _native_or_none("split plant", backend,
                                lambda: NativeSplitPlant(robot, q0, v0, effects, arm_dt, satellite_dt))
        if plant is not None:
            return plant
    return SplitPlant(robot, q0, v0, effects, arm_dt, satellite_dt, latency_ms)


def _native_or_none(what: str, backend: str, make: Callable[[], _T]) -> _T | None:
    """``make()`` where the native core can be had, else ``None``, saying why once (``what``: the part).

    ``backend`` ``"native"``: ``NativeUnavailableError`` instead of ``None``; ``"auto"``: ask :func:`available`.
    """
    ok, why = available() if backend == "auto" else (True, "")
    if ok:
        try:
            return make()
        except NativeUnavailableError as exc:
            if backend == "native":
                raise
            why = str(exc)
    if (what, why) not in _FALLBACK_SAID:
        _FALLBACK_SAID.add((what, why))
        log.warning("native %s unavailable (%s): using the Python one", what, why.splitlines()[0])
    return None


# ---------------------------------------------------------------------------------------------------------- control
def control_layout(n: int) -> dict[str, slice]:
    """The controller core's output block for an ``n``-joint arm (``ControlLayout`` of control_core.hpp)."""
    return _layout({"com": 3, "h": 6, "ee_p": 3, "ee_quat": 4, "manip": 1, "f_b": 3, "tau_b": 3, "tau": n,
                    "f_c": 3, "tau_c": 3, "f_c_app": 3, "tau_c_app": 3, "w_e": 6, "tau_null": n, "x_e": 6,
                    "com_err": 3, "lyap": 1, "p": 6, "w": 36, "p_reg": 6, "gain": 6, "p_t": 3, "q_t": 4, "p_cd": 3})


def _layout(sizes: dict[str, int]) -> dict[str, slice]:
    """Consecutive fields of these sizes: name -> its slice, and ``"size"`` -> the empty slice at the end."""
    out: dict[str, slice] = {}
    i = 0
    for name, size in sizes.items():
        out[name] = slice(i, i + size)
        i += size
    out["size"] = slice(i, i)
    return out


class ControlTelemetry:
    """What the offline loop records of the state a control step evaluated, as :class:`SpaceRobotState` names it.

    ``com_position`` (world, m), ``momentum`` (``[h_t; h_r]`` about the CoM, world axes; N s, N m s),
    ``com_velocity`` (m/s), ``ee_position`` (world, m), ``ee_quaternion`` (x, y, z, w), ``manipulability`` (eq. 29).
    """

    __slots__ = ("com_position", "com_velocity", "ee_position", "ee_quaternion", "manipulability", "momentum")

    def __init__(self, block: np.ndarray, lay: dict[str, slice], mass: float) -> None:
        self.com_position = block[lay["com"]]
        self.momentum = block[lay["h"]]
        self.com_velocity = self.momentum[:3] / mass
        self.ee_position = block[lay["ee_p"]]
        self.ee_quaternion = block[lay["ee_quat"]]
        self.manipulability = float(block[lay["manip"].start])


class PythonControlStep:
    """One control step in Python: ``robot.state(q, v)`` and ``controller.compute(state, held_base_wrench)``."""

    def __init__(self, robot: SpaceRobotModel, controller: WorkspaceFixationController) -> None:
        self.robot = robot
        self.controller = controller

    def __call__(self, q: np.ndarray, v: np.ndarray,
                 held_base_wrench: np.ndarray | None = None) -> tuple[ControlOutput, SpaceRobotState]:
        """The command for the estimate ``(q, v)`` (trusted: not checked, as the offline loop's), and the state."""
        state = self.robot.state(q, v, check=False)
        return self.controller.compute(state, held_base_wrench=held_base_wrench), state


class NativeControlStep(_CoreOwner):
    """:class:`PythonControlStep` in one C++ call (``satellite_sim/native/control_core.hpp``), for offline runs.

    The controller object stays the owner of the strategy, the gains, the targets and the counters: the core
    reads them (``law_parameters``) whenever its ``revision`` changed, the targets it captures at the first step
    are set on it (``capture_targets``), and its counters count the core's steps. The state is not returned
    whole: a :class:`ControlTelemetry` has what the loop records. The two agree to rounding
    (``test/test_native_control.py``): the 6 x 6 inverse, the solve and the eigendecomposition are Eigen's here,
    LAPACK's in numpy. ``NativeUnavailableError`` if the core cannot be built or does not cover the model.
    """

    _DESTROY = "cc_destroy"

    def __init__(self, robot: SpaceRobotModel, controller: WorkspaceFixationController) -> None:
        lib = load()
        self.robot = robot
        self.controller = controller
        self._ints, self._reals = _model_buffers(robot)
        effort = np.ascontiguousarray(robot.effort_limit, dtype=np.float64)
        handle = lib.cc_create(self._ints.ctypes.data, self._reals.ctypes.data, float(robot.mass), effort.ctypes.data)
        if not handle:
            raise NativeUnavailableError(f"cc_create: {lib.sp_error().decode()}")
        self._handle = handle
        self._lib = lib
        self._lay = lay = control_layout(robot.n)
        size = lib.cc_output_size(handle)
        if size != lay["size"].start:
            raise NativeUnavailableError(f"controller core output of {size} values, expected {lay['size'].start}")
        # (as_array's dtype is "<f8", whose buffer format "<d" the core's inputs do not take: the outputs feed the
        # plant's step, so the block is viewed as the native float64, format "d")
        self._out = np.ctypeslib.as_array(lib.cc_output(handle), shape=(size,)).view(np.float64)
        assert _MODULE is not None
        self._control = _MODULE.control
        self._revision = -1
        self._params = np.zeros(23)

    def law_parameters(self) -> np.ndarray:
        """The controller's ``law_parameters()``, asked again only when its ``revision`` changed."""
        c = self.controller
        if c.revision != self._revision:
            self._params = c.law_parameters()
            self._revision = c.revision
        return self._params

    def __call__(self, q: np.ndarray, v: np.ndarray,
                 held_base_wrench: np.ndarray | None = None) -> tuple[ControlOutput, ControlTelemetry]:
        """The command for the estimate ``(q, v)``, and what the loop records of the state.

        ``q``, ``v`` and ``held_base_wrench`` are taken as they are when they are float64 vectors of their size,
        else converted; a wrong size raises ``ValueError`` (and nothing changes).
        """
        c = self.controller
        flags = self._control(self._handle, q, v, held_base_wrench, self.law_parameters())
        if flags == CONVERT:
            robot = self.robot
            q = np.ascontiguousarray(q, dtype=np.float64)
            v = np.ascontiguousarray(v, dtype=np.float64)
            if q.shape != (robot.nq,) or v.shape != (robot.nv,):
                raise ValueError(f"q and v must have shapes ({robot.nq},) and ({robot.nv},), got {q.shape} and "
                                 f"{v.shape}")
            held = _contiguous(_check_vec(held_base_wrench, 6, "held_base_wrench"))
            flags = self._control(self._handle, q, v, held, self._params)
            if flags == CONVERT:
                raise RuntimeError("split_core.control refused converted inputs")  # (a bug, not bad input)
        block = self._out.copy()
        lay = self._lay
        if self._params[1] == 0.0 or self._params[9] == 0.0:  # the targets this step captured from the state
            c.capture_targets(block[lay["p_t"]], block[lay["q_t"]], block[lay["p_cd"]])
        joint_sat, force_sat, torque_sat = bool(flags & 1), bool(flags & 2), bool(flags & 4)
        c.count_step(joint_sat, force_sat, torque_sat, bool(flags & 8))
        modes = EndEffectorModes.from_factors(block[lay["p"]], block[lay["w"]].reshape(6, 6), block[lay["p_reg"]],
                                              block[lay["gain"]])
        out = ControlOutput(block[lay["f_b"]], block[lay["tau_b"]], block[lay["tau"]], block[lay["f_c"]],
                            block[lay["tau_c"]], block[lay["f_c_app"]], block[lay["tau_c_app"]], block[lay["w_e"]],
                            block[lay["tau_null"]], block[lay["x_e"]], block[lay["com_err"]],
                            float(block[lay["lyap"].start]), joint_sat, force_sat, torque_sat, c.strategy, modes)
        return out, ControlTelemetry(block, lay, self.robot.mass)


def make_control_step(robot: SpaceRobotModel, controller: WorkspaceFixationController,
                      backend: str = "auto") -> PythonControlStep | NativeControlStep:
    """The offline loop's control step of ``backend``.

    ``"native"``: :class:`NativeControlStep` (:class:`NativeUnavailableError` if it cannot be had); ``"python"``:
    :class:`PythonControlStep`; ``"auto"``: native if it can be had, else Python (saying why, once, in the log).
    """
    if backend not in ("auto", "native", "python"):
        raise ValueError(f"backend must be 'auto', 'native' or 'python', got {backend!r}")
    native = None if backend == "python" else _native_or_none(
        "control step", backend, lambda: NativeControlStep(robot, controller))
    return native if native is not None else PythonControlStep(robot, controller)


# ---------------------------------------------------------------------------------------------------------- estimator
class NativeBaseStateEstimator(_CoreOwner):
    """:class:`~space_robot_control.estimation.BaseStateEstimator` in C++ (``native/estimator_core.hpp``).

    The same interface (``add_joints``, ``add_base``, ``add_wrench``, ``estimate``, ``ready``, ``time``,
    ``momentum_origin``, ``unmatched_base_samples``) and the same errors for bad input, checked here before the
    core sees it; the same arithmetic (``test/test_native_estimator.py``). ``NativeUnavailableError`` if the core
    cannot be built or does not cover the model.
    """

    _DESTROY = "es_destroy"

    def __init__(self, robot: SpaceRobotModel, history: int = 64, stamp_tolerance: float = 2.5e-4) -> None:
        """As :class:`BaseStateEstimator`."""
        if history < 2:
            raise ValueError(f"history must be >= 2, got {history}")
        lib = load()
        self.robot = robot
        self.n = robot.n
        self.tolerance = float(stamp_tolerance)
        self._ints, self._reals = _model_buffers(robot)
        handle = lib.es_create(self._ints.ctypes.data, self._reals.ctypes.data, float(robot.mass), int(history),
                               self.tolerance)
        if not handle:
            raise NativeUnavailableError(f"es_create: {lib.sp_error().decode()}")
        self._handle = handle
        self._lib = lib
        nq, nv = robot.nq, robot.nv
        self._out = np.ctypeslib.as_array(lib.es_output(handle), shape=(nq + nv + 9,)).view(np.float64)
        self._nq, self._nv = nq, nv
        assert _MODULE is not None
        self._call = _MODULE.estimator
        self._last_joint_t: float | None = None
        self._last_wrench_t: float | None = None
        self._read = False  # the output block holds the current estimate



    # ------------------------------------------------------------------ inputs (checked as the Python class does)
    def add_wrench(self, t: float, f_b: np.ndarray, tau_b: np.ndarray) -> None:
        """:meth:`BaseStateEstimator.add_wrench`."""
        w = check_wrench(f_b, tau_b)
        t = float(t)
        if self._last_wrench_t is not None and t < self._last_wrench_t:
            raise ValueError(f"wrench time {t} is older than the last one {self._last_wrench_t}")
        self._last_wrench_t = t
        self._read = False
        self._call(self._handle, 2, t, w, None)

    def add_joints(self, t: float, q_joints: np.ndarray, qdot_joints: np.ndarray, check: bool = True) -> None:
        """:meth:`BaseStateEstimator.add_joints` (``check=False``: the caller vouches for finite arrays of ``n``)."""
        if check:
            qj, vj = check_joint_sample(q_joints, qdot_joints, self.n, copy=False)  # (the core copies them)
        else:
            qj, vj = q_joints, qdot_joints
        t = float(t)
        if self._last_joint_t is not None and t <= self._last_joint_t:
            raise ValueError(f"joint stamp {t} is not newer than the last one {self._last_joint_t}")
        if self._call(self._handle, 0, t, qj, vj) == CONVERT:
            self._call(self._handle, 0, t, np.ascontiguousarray(qj, dtype=np.float64),
                       np.ascontiguousarray(vj, dtype=np.float64))
        self._last_joint_t = t
        self._read = False

    def add_base(self, t: float, position: np.ndarray, quaternion_xyzw: np.ndarray, twist: np.ndarray) -> None:
        """:meth:`BaseStateEstimator.add_base`."""
        pose, tw = check_base_sample(position, quaternion_xyzw, twist, normalize=False)  # (the core normalises)
        self._read = False
        if self._call(self._handle, 1, float(t), pose, tw) == REFUSED:
            raise RuntimeError("the estimator core refused a base sample check_base_sample took")  # (a bug)

    def _stepped(self, last_joint_t: float, last_wrench_t: float | None) -> None:
        """After the offline loop's core fed samples up to ``last_joint_t`` and wrenches up to ``last_wrench_t``."""
        self._last_joint_t = last_joint_t
        if last_wrench_t is not None:
            self._last_wrench_t = last_wrench_t
        self._read = False

    # ------------------------------------------------------------------ output
    def _block(self) -> np.ndarray:
        if not self._read:
            self._call(self._handle, 3, 0.0, None, None)
            self._read = True
        return self._out

    @property
    def ready(self) -> bool:
        """True once a base sample has been anchored to a joint sample."""
        return bool(self._block()[self._nq + self._nv + 7])

    @property
    def time(self) -> float | None:
        """Stamp (s) of the current estimate (the newest joint sample), or ``None``."""
        out = self._block()
        return float(out[self._nq + self._nv + 6]) if out[self._nq + self._nv + 7] else None

    @property
    def unmatched_base_samples(self) -> int:
        """Base samples anchored to a joint sample more than ``stamp_tolerance`` away (counted, still used)."""
        return int(self._block()[self._nq + self._nv + 8])

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """``(q, v)`` at :attr:`time`: base pose and twist propagated, joints as sampled (copies)."""
        out = self._block()
        nq, nv = self._nq, self._nv
        if not out[nq + nv + 7]:
            raise RuntimeError("no estimate yet: needs a base sample and a joint sample")
        return out[:nq].copy(), out[nq : nq + nv].copy()

    @property
    def momentum_origin(self) -> np.ndarray | None:
        """The propagated momentum about the world origin, world axes ``[h_t; h_O,r]`` (N s, N m s)."""
        out = self._block()
        nq, nv = self._nq, self._nv
        return out[nq + nv : nq + nv + 6].copy() if out[nq + nv + 7] else None


def make_estimator(robot: SpaceRobotModel, backend: str = "auto") -> BaseStateEstimator | NativeBaseStateEstimator:
    """The offline loop's base-state estimator of ``backend``.

    ``"native"``: :class:`NativeBaseStateEstimator` (:class:`NativeUnavailableError` if it cannot be had);
    ``"python"``: :class:`BaseStateEstimator`; ``"auto"``: native if it can be had, else Python (saying why, once).
    """
    if backend not in ("auto", "native", "python"):
        raise ValueError(f"backend must be 'auto', 'native' or 'python', got {backend!r}")
    native = None if backend == "python" else _native_or_none(
        "estimator", backend, lambda: NativeBaseStateEstimator(robot))
    return native if native is not None else BaseStateEstimator(robot)


# ---------------------------------------------------------------------------------------------------------- loop
def loop_layout(n: int) -> dict[str, slice]:
    """The columns of a :class:`LoopBlock`'s ``rows`` for an ``n``-joint arm (``run_steps`` of loop_core.hpp).

    ``q``, ``qd``, ``effort``: the joint state the arm measured (``/arm/joint_states``); ``tau``: the command;
    ``com``, ``h`` (``[h_t; h_r]``), ``ee_p``, ``ee_quat``, ``manip``: the state the control step evaluated.
    """
    return _layout({"q": n, "qd": n, "effort": n, "tau": n, "com": 3, "h": 6, "ee_p": 3, "ee_quat": 4, "manip": 1})


TICK_LAYOUT = {"odom": slice(0, 13), "wrench_cmd": slice(13, 19), "wrench_applied": slice(19, 25)}
"""The columns of a :class:`LoopBlock`'s ``ticks``: the odometry (position, quaternion x y z w, twist ``[v; w]``),
the base wrench commanded at the tick and the one the satellite applies from it (after delay and saturation)."""
_LOOP_COUNTS = 7  # kCounts of loop_core.hpp
_NO_ESTIMATE = -1000


class LoopBlock:
    """Steps ``k0 .. k0 + steps - 1`` of :class:`NativeOfflineLoop`: what the loop records of each.

    ``rows`` (steps x :func:`loop_layout`), one per step; ``ticks`` (x :data:`TICK_LAYOUT`), one per satellite
    tick among them (``k % ratio == 0``), in order; ``tick_steps``, the steps they belong to. Views of the loop's
    tables, valid until its next :meth:`NativeOfflineLoop.run`.
    """

    __slots__ = ("k0", "rows", "steps", "tick_steps", "ticks")

    def __init__(self, k0: int, steps: int, rows: np.ndarray, ticks: np.ndarray, tick_steps: np.ndarray) -> None:
        self.k0 = k0
        self.steps = steps
        self.rows = rows
        self.ticks = ticks
        self.tick_steps = tick_steps


class NativeOfflineLoop:
    """Many steps of :func:`satellite_sim.experiment.run_offline`'s loop in one C++ call (``native/loop_core.hpp``).

    Over the three native parts the loop would call one by one: ``plant`` (:class:`NativeSplitPlant`),
    ``estimator`` (:class:`NativeBaseStateEstimator`) and ``control`` (:class:`NativeControlStep`), in the loop's
    order per 1 ms step, with the loop's arithmetic; the three objects stay the owners of their state (their
    steps, noise batches, stamps, and the controller's counters are brought up to date after each call). What the
    loop records comes back as a :class:`LoopBlock`; the caller packs and writes it. A bag written through this
    loop holds the messages, byte for byte, of one written step by step with the same parts
    (``test/test_native_loop.py``).

    The step-by-step loop still takes the steps this one does not: the first (it captures the controller's targets),
    a step whose sample the estimator refuses (the loop stops before it, and the estimator's error is raised there),
    and the last.
    """

    def __init__(self, plant: NativeSplitPlant, estimator: NativeBaseStateEstimator, control: NativeControlStep,
                 block: int = 256) -> None:
        if not (isinstance(plant, NativeSplitPlant) and isinstance(estimator, NativeBaseStateEstimator)
                and isinstance(control, NativeControlStep)):
            raise NativeUnavailableError("the native loop needs the native plant, estimator and control step")
        n = plant.robot.n
        if estimator.n != n or control.robot.n != n:
            raise ValueError("the plant, estimator and control step are of different robots")
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        load()
        assert _MODULE is not None
        self._run = _MODULE.run
        self.plant, self.estimator, self.control = plant, estimator, control
        self.block = int(block)
        self.layout = loop_layout(n)
        self._rows = np.zeros((self.block, self.layout["size"].start))
        self._ticks = np.zeros((self.block // plant.ratio + 1, 25))
        self._counts = np.zeros(_LOOP_COUNTS, dtype=np.int64)

    def ready(self) -> bool:
        """True when :meth:`run` can take the next step: the estimator has an estimate and the controller targets."""
        params = self.control.law_parameters()
        return bool(params[1] and params[9]) and self.estimator.ready

    def run(self, k0: int, contacts: np.ndarray, held: np.ndarray) -> LoopBlock:
        """Steps ``k0, k0 + 1, ...`` (at most :attr:`block`; fewer where it stops early, see the class).

        ``k0``: the plant's next step (``plant.steps``); ``contacts`` (m x 6, float64): the contact wrench of each
        step; ``held`` (6, float64): the base wrench of the last tick, updated in place at each tick.
        ``ValueError`` (nothing done) if not :meth:`ready` or the arguments do not fit.
        """
        plant = self.plant
        if k0 != plant.steps:
            raise ValueError(f"k0 = {k0} is not the plant's next step {plant.steps}")
        if len(contacts) > self.block:
            raise ValueError(f"at most {self.block} steps per call, got {len(contacts)}")
        if not self.ready():
            raise ValueError("the loop needs an estimate and the controller's targets (take the first step outside)")
        est, control, counts = self.estimator, self.control, self._counts
        done = self._run(plant._handle, est._handle, control._handle, control.law_parameters(), k0, contacts,
                         self._rows, self._ticks, held, counts)
        ratio = plant.ratio
        tick_steps = np.arange(-(-k0 // ratio) * ratio, k0 + done, ratio)
        if done:
            plant._stepped(done, int(counts[5]))
            est._stepped((k0 + done - 1) * plant.arm_dt,
                         int(tick_steps[-1]) * plant.arm_dt if tick_steps.size else None)
        control.controller.count_steps(*(int(x) for x in counts[:5]))
        if counts[6]:
            what = "the estimator had no estimate" if counts[6] == _NO_ESTIMATE else \
                f"the plant refused its inputs ({int(counts[6])})"
            raise RuntimeError(f"native loop stopped at step {k0 + done}: {what}")  # (a bug, not bad input)
        return LoopBlock(k0, done, self._rows[:done], self._ticks[: tick_steps.size], tick_steps)


def make_offline_loop(plant: object, estimator: object, control: object, backend: str = "auto",
                      block: int = 256) -> NativeOfflineLoop | None:
    """The offline loop's core of ``backend``, or ``None`` for the step-by-step loop.

    ``"native"``: a :class:`NativeOfflineLoop` (its parts must be native, else :class:`NativeUnavailableError`);
    ``"python"``: ``None``; ``"auto"``: the native one where the three parts are native, else ``None``.
    """
    if backend not in ("auto", "native", "python"):
        raise ValueError(f"backend must be 'auto', 'native' or 'python', got {backend!r}")
    if backend == "python":
        return None
    try:
        return NativeOfflineLoop(plant, estimator, control, block)  # type: ignore[arg-type]
    except NativeUnavailableError:  # (not every part native)
        if backend == "native":
            raise
        return None
