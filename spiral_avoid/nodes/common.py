"""What every node shares: parameter declaration from the core schema, time helpers, ``main``.

Parameters: each node declares its keys (its own and the common ``/**`` ones) with descriptors built
from :mod:`spiral_avoid.core.params` (type, range, unit, read-only). Defaults are the values of
the package's ``params/spiral_avoid.yaml``; a ``--params-file`` given with ``--ros-args`` overrides
them. Every value is validated by the same code the in-process tools use, and a bad value stops the
node with one clear line (exit status 2) instead of a traceback.

What :func:`run_node` (every node executable's ``main``) checks before the node starts spinning, each
failure one ``[ERROR] <node>: ...`` line on stderr and exit status 2:

1. each ``--params-file`` of the ROS arguments: present, readable, UTF-8, YAML (line and column of a
   syntax error), a mapping of node sections (:func:`check_params_file`);
2. the ROS arguments as rcl parses them (unknown ``--ros-args`` flags, a ``-p`` without a rule, a
   file rcl cannot parse): rclpy's exception becomes one line;
3. while the node is built: each parameter's type and range (descriptors from the core schema), and
   the rules between parameters (:data:`~spiral_avoid.core.params.CROSS_CHECKS`, e.g.
   ``thrust_min_n < thrust_max_n``) on each group of values as it is declared;
4. no override (file or ``-p``) names a parameter the node does not declare (a typo would otherwise
   be ignored silently): first against the tables, before the node declares its own parameters
   (:func:`check_known_overrides`), then against what it really declared, with the cross-checks over
   everything it declared, once it is built.
"""

from __future__ import annotations

import contextlib
import faulthandler
import gc
import math
import os
import re
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import rclpy
import rclpy.context
import rclpy.utilities
import yaml
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.utilities import try_shutdown

from spiral_avoid.core.errors import ParameterError, SpiralAvoidError
from spiral_avoid.core.local_params import LOCAL_SCHEMA, RUNTIME
from spiral_avoid.core.params import COMMON, SCHEMA, ParamSpec, cross_check, load_params, removed_hint, validate_value
from spiral_avoid.nodes import realtime
from spiral_avoid.nodes.qos_events import drop_qos_event_handlers
from spiral_avoid.nodes.realtime import RealtimeResult

_TYPES = {
    "float": Parameter.Type.DOUBLE,
    "int": Parameter.Type.INTEGER,
    "bool": Parameter.Type.BOOL,
    "str": Parameter.Type.STRING,
    "float_list": Parameter.Type.DOUBLE_ARRAY,
}


class NodeConfigError(SpiralAvoidError):
    """A node cannot start with the parameters it was given."""


def descriptor(name: str, spec: ParamSpec) -> ParameterDescriptor:
    """ROS parameter descriptor of a core :class:`ParamSpec`."""
    d = ParameterDescriptor(
        name=name,
        type=_TYPES[spec.kind].value,
        description=f"{spec.doc} [{spec.unit}]" if spec.unit else spec.doc,
        read_only=spec.read_only,
    )
    if spec.kind == "float" and spec.lo is not None and spec.hi is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo), to_value=float(spec.hi), step=0.0)]
    elif spec.kind == "int" and spec.lo is not None and spec.hi is not None:
        d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi), step=1)]
    if spec.kind == "float_list" and spec.length is not None:
        d.additional_constraints = f"{spec.length} numbers in [{spec.lo:g}, {spec.hi:g}]"
    return d


def declare_node_params(node: Node, section: str, *, extra: Mapping[str, ParamSpec] | None = None) -> dict[str, Any]:
    """Declare ``section``'s parameters on ``node`` and return the validated values.

    Raises :class:`NodeConfigError` naming the key when a value has the wrong type or range.
    """
    check_known_overrides(node, section)
    defaults = load_params()[section]
    specs: dict[str, ParamSpec] = {**COMMON, **SCHEMA[section], **(extra or {})}
    values: dict[str, Any] = {}
    for key, spec in specs.items():
        default = defaults.get(key)
        if default is None:
            raise NodeConfigError(f"{node.get_name()}: no default for parameter '{key}'")
        values[key] = declare_checked(node, key, default, spec)
    check_rules(node.get_name(), values)
    node.add_on_set_parameters_callback(_reject_read_only_changes(specs))
    return values


def may_declare(section: str) -> set[str]:
    """Every parameter a node of ``section`` declares: the shared schema's, its own
    (:data:`~spiral_avoid.core.local_params.LOCAL_SCHEMA`), the run-time ones and ``use_sim_time``."""
    return {*COMMON, *SCHEMA.get(section, {}), *LOCAL_SCHEMA.get(section, {}), *RUNTIME, "use_sim_time"}


def check_known_overrides(node: Node, section: str) -> None:
    """Before a node declares anything of its own: every override given to it (``--params-file``,
    ``-p``) names a parameter it will declare (a typo would otherwise be ignored silently, ROS's
    default); raises :class:`NodeConfigError`. Checked once per node."""
    if getattr(node, "_spiral_overrides_checked", False):
        return
    node._spiral_overrides_checked = True  # type: ignore[attr-defined]
    known = may_declare(section) | set(getattr(node, "_parameters", {}))
    unknown = sorted(k for k in getattr(node, "_parameter_overrides", {}) if k not in known)
    if unknown:
        raise NodeConfigError(_unknown_message(node.get_name(), unknown))


def _unknown_message(name: str, unknown: list[str]) -> str:
    hints = "".join(removed_hint(k) for k in unknown)
    return (f"{name}: unknown parameter{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
            f"(given by --params-file or -p; the node declares no such parameter){hints}")


def check_rules(where: str, values: Mapping[str, Any]) -> None:
    """The cross-checks between parameters (:data:`~spiral_avoid.core.params.CROSS_CHECKS`) on ``values``;
    raises :class:`NodeConfigError`."""
    try:
        cross_check(where, values)
    except ParameterError as exc:
        raise NodeConfigError(str(exc)) from exc


def _reject_read_only_changes(specs: Mapping[str, ParamSpec]) -> Callable[[list[Parameter]], SetParametersResult]:
    def cb(params: list[Parameter]) -> SetParametersResult:
        for p in params:
            spec = specs.get(p.name)
            if spec is None:
                continue
            try:
                validate_value("set_parameters", p.name, p.value, spec)
            except ParameterError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    return cb


def stamp_to_s(stamp: Any) -> float:
    """builtin_interfaces/Time -> seconds."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def all_finite(*values: float) -> bool:
    """True when every value is a finite float."""
    return all(isinstance(v, float | int) and math.isfinite(v) for v in values)


TIMING_TRACE_PARAM = "timing_trace_dir"


def declare_checked(node: Node, key: str, default: Any, spec: ParamSpec) -> Any:
    """Declare one parameter with its descriptor and return its validated value.

    Raises :class:`NodeConfigError` naming the node and key (wrong type or range of an override).
    """
    try:
        param = node.declare_parameter(key, default, descriptor(key, spec))
    except ParameterException as exc:
        raise NodeConfigError(f"{node.get_name()}: parameter '{key}': {override_error(key, exc)}") from exc
    try:
        return validate_value(node.get_name(), key, param.value, spec)
    except ParameterError as exc:
        raise NodeConfigError(str(exc)) from exc


def override_error(key: str, exc: Exception) -> str:
    """rclpy's refusal of an override as a short reason (its messages end in ``": <key>"``)."""
    return str(exc).removesuffix(f": {key}")


def schedule_node(node: Node) -> RealtimeResult:
    """Declare the run-time parameters every node has and apply them to the process; first drop the
    node's QoS event handlers (:func:`~.qos_events.drop_qos_event_handlers`: most of an executor wait).

    ``realtime_priority`` (see :mod:`.realtime`): a refusal is logged as a warning and reported on
    ``/diagnostics`` (``scheduling``). ``timing_trace_dir``: the node's loop timing (if it times one)
    also writes its trace there. A value out of range raises :class:`NodeConfigError`.
    """
    drop_qos_event_handlers(node)  # off every executor wait; incompatible publishers: NodeHealth reports them
    priority = int(declare_checked(node, realtime.PARAM, 0, RUNTIME[realtime.PARAM]))
    trace_dir = str(declare_checked(node, TIMING_TRACE_PARAM, "", RUNTIME[TIMING_TRACE_PARAM]))
    health = getattr(node, "health", None)
    loop = getattr(health, "loop", None)
    if trace_dir and loop is not None:
        path = Path(trace_dir) / f"{node.get_name()}.csv"
        try:
            loop.trace_to(path)
        except OSError as exc:
            raise NodeConfigError(
                f"{node.get_name()}: parameter '{TIMING_TRACE_PARAM}': cannot write {path}: {exc.strerror or exc}"
            ) from exc
    result = realtime.apply_realtime_priority(priority)
    log = node.get_logger()
    if result.ok:
        if priority:
            log.info(f"scheduling: {result.describe()}")
    else:
        log.warning(f"scheduling: {result.describe()}")
    if health is not None and hasattr(health, "info"):
        health.info(scheduling=result.describe())
    return result


NODE_SWITCH_INTERVAL_S = 5e-4
"""Interpreter switch interval of every node process (s; CPython's default is 5 ms).

A node's second thread (the simulator's wall-clock loop, the bridge's MAVLink receiver, rclpy's
own) that wakes while the executor thread runs Python waits for the GIL up to this long, which
goes straight into the 40 Hz period's jitter.
"""


SHUTDOWN_AFTER_SIGNAL_S = 1.0
"""How long (s) an exception out of ``spin`` may precede the context's shutdown and still count as
the stop a signal asked for (rclpy shuts down from a thread of its own, after the signal)."""


class StopSignals:
    """SIGINT and SIGTERM as a request to stop, not an exception at whatever line runs.

    Python's default SIGINT handler raises ``KeyboardInterrupt`` wherever the main thread happens to
    be: half-way through an rclpy ``Task.__init__`` (whose ``__del__`` then prints a traceback), inside
    a message conversion (a ``RuntimeError`` out of pybind11), or in a callback between a publish and
    its bookkeeping. Installed *before* ``rclpy.init``, these handlers only record the signal; rclpy's
    own handler, which chains to them, still shuts the context down from its signal thread, so
    ``spin`` ends with ``ExternalShutdownException`` at a clean point. A second signal while the node
    still runs raises ``KeyboardInterrupt`` as before, so a stuck stop can still be broken; once the
    clean-up has begun (:meth:`cleaning_up`: destroying the node, closing a bag) signals are only
    recorded, so no exception cuts the clean-up short (SIGKILL remains the hard stop).

    A stop that is still running :data:`STUCK_STOP_REPORT_S` after the first signal writes every
    thread's Python stack to stderr (``faulthandler``, whose watchdog thread needs no GIL, so a
    deadlocked interpreter still reports), once, and goes on: what hangs a stop is then on record.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)
    STUCK_STOP_REPORT_S = 10.0

    def __init__(self) -> None:
        self.received: list[int] = []
        self._cleaning = False

    def cleaning_up(self) -> None:
        """From now on a signal is recorded, never raised (the clean-up runs to its end)."""
        self._cleaning = True

    def install(self) -> StopSignals:
        """Take over SIGINT and SIGTERM in this (main) thread; a no-op elsewhere (signals belong to it)."""
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, _frame: object) -> None:
        self.received.append(signum)
        if len(self.received) == 1 and sys.stderr is not None:
            with contextlib.suppress(Exception):  # a report is a nicety: never a reason to fail the stop
                faulthandler.dump_traceback_later(self.STUCK_STOP_REPORT_S, repeat=False, file=sys.stderr)
        if len(self.received) > 1 and not self._cleaning:
            raise KeyboardInterrupt

    @property
    def requested(self) -> bool:
        """Whether a stop signal has arrived."""
        return bool(self.received)


STOP = StopSignals()
"""The process's stop request (installed by :func:`init_ros` and the recorder)."""


def shutdown_follows(within_s: float, context: rclpy.context.Context | None = None) -> bool:
    """Whether ``context`` (default: rclpy's default context) is, or within ``within_s`` seconds becomes, shut down."""
    deadline = time.monotonic() + within_s
    while rclpy.utilities.ok(context=context):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


# --- start-up checks (see the module doc) ------------------------------------------------------------

ROS_ARGS = "--ros-args"
_ROS_FLAGS_WITH_VALUE = frozenset(
    {"-p", "--param", "-r", "--remap", "-e", "--enclave", "--params-file", "--log-level", "--log-config-file",
     "--log-file-name"}
)
"""ROS arguments (rcl) whose value is the next token."""


def ros_params_files(argv: list[str]) -> list[str]:
    """The ``--params-file`` values inside the ``--ros-args`` sections of ``argv`` (a trailing flag
    without a value is left to rcl, which reports it)."""
    files: list[str] = []
    inside = False
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == ROS_ARGS:
            inside = True
        elif arg == "--":
            inside = False
        elif inside and arg in _ROS_FLAGS_WITH_VALUE and i + 1 < len(argv):
            if arg == "--params-file":
                files.append(argv[i + 1])
            i += 1
        i += 1
    return files


def check_params_file(path: str) -> None:
    """A ROS parameter file is readable, UTF-8, YAML and a mapping of node sections; raises
    :class:`NodeConfigError` with a one-line reason (rcl's own parser says "Error parsing a event near
    line 0" for most of these)."""
    where = f"--params-file {path}"
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise NodeConfigError(f"{where}: cannot read it ({exc.strerror or exc})") from exc
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise NodeConfigError(f"{where}: not UTF-8 text (byte 0x{data[exc.start]:02x} on line {line})") from exc
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise NodeConfigError(f"{where}: not valid YAML ({_yaml_reason(exc)})") from exc
    if not isinstance(doc, dict) or not all(isinstance(v, dict) for v in doc.values()):
        raise NodeConfigError(f"{where}: must be a mapping of node names to 'ros__parameters' sections")


def _yaml_reason(exc: yaml.YAMLError) -> str:
    """A PyYAML error as one line: the problem and where (1-based line and column)."""
    problem = getattr(exc, "problem", None) or getattr(exc, "context", None)
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    if problem and mark is not None:
        return f"{problem} at line {mark.line + 1}, column {mark.column + 1}"
    return " ".join(str(exc).split())


_RCL_LOCATION = re.compile(r",? at /[^,]*?:\d+")


def ros_args_error(exc: BaseException) -> str:
    """rclpy's exception for ROS arguments rcl refused (``RCLError``, ``UnknownROSArgsError``) as one line."""
    if type(exc).__name__ == "UnknownROSArgsError":  # str(exc) is the list's repr: "['--bogus']"
        return f"unknown ROS arguments: {str(exc).strip('[]').replace(chr(39), '')}"
    text = " ".join(_RCL_LOCATION.sub("", str(exc)).split())
    return text.removeprefix("failed to initialize rcl: ") or type(exc).__name__


@contextlib.contextmanager
def _stderr_kept_unless_failed() -> Iterator[None]:
    """Hold what is written to file descriptor 2 (C code included) for the duration, and write it
    out afterwards unless the block raised. Only for start-up, before the node has threads."""
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2: nothing to hold
        yield
        return
    try:
        with tempfile.TemporaryFile() as held:
            os.dup2(held.fileno(), 2)
            ok = False
            try:
                yield
                ok = True
            finally:
                sys.stderr.flush()
                os.dup2(saved, 2)
            if ok:
                held.seek(0)
                data = held.read()
                if data:
                    os.write(2, data)
    finally:
        os.close(saved)


def check_overrides(node: Node) -> None:
    """After the node is built: every override given to it (``--params-file``, ``-p``) names a parameter
    it declared, and the cross-checks hold over all it declared; raises :class:`NodeConfigError`."""
    declared: Mapping[str, Parameter] = getattr(node, "_parameters", {})
    given = getattr(node, "_parameter_overrides", {})
    unknown = sorted(k for k in given if k not in declared and k not in RUNTIME)
    if unknown:
        raise NodeConfigError(_unknown_message(node.get_name(), unknown))
    check_rules(node.get_name(), {k: p.value for k, p in declared.items()})


def _node_name(factory: Callable[[], Node]) -> str:
    """The name a node factory's module gives its node (``NODE_NAME``), for messages before it exists."""
    module = sys.modules.get(getattr(factory, "__module__", ""))
    return str(getattr(module, "NODE_NAME", getattr(factory, "__name__", "node")))


def refuse(name: str, reason: str) -> int:
    """One line on stderr, exit status 2."""
    text = " ".join(reason.split())
    print(f"[ERROR] {text if text.startswith(name) else f'{name}: {text}'}", file=sys.stderr)
    return 2


START_ERRORS = (NodeConfigError, SpiralAvoidError, ParameterException, NameValidationException)
"""Exceptions out of building a node that mean "bad configuration" (one line, exit 2), not a crash."""


def init_ros(name: str, args: list[str]) -> int | None:
    """The start every node executable shares: the interpreter's switch interval, each ``--params-file``
    checked, the stop signals (:class:`StopSignals`), ``rclpy.init``. None when rclpy is up; 0 when a stop
    signal came first; else the exit status 2, with one line naming ``name``
    and the reason on stderr (rcl's own lines are kept back)."""
    if sys.getswitchinterval() > NODE_SWITCH_INTERVAL_S:
        sys.setswitchinterval(NODE_SWITCH_INTERVAL_S)
    try:
        for path in ros_params_files(args):
            check_params_file(path)
    except NodeConfigError as exc:
        return refuse(name, str(exc))
    STOP.install()  # before rclpy.init, so that rclpy's handler chains to it (see StopSignals)
    try:
        with _stderr_kept_unless_failed():  # rcl logs its own lines before it raises: only ours is shown
            rclpy.init(args=args)
    except Exception as exc:  # RCLError / UnknownROSArgsError: rcl refused the ROS arguments
        try_shutdown()
        return refuse(name, ros_args_error(exc))
    if STOP.requested:  # stopped before rclpy's handler was there to shut the context down
        try_shutdown()
        return 0
    return None


def run_node(factory: Callable[[], Node], *, multithreaded: bool = False, argv: list[str] | None = None) -> int:
    """Jazzy-style ``main``: check the arguments, init, build, spin, clean shutdown on Ctrl-C or external
    shutdown.

    Returns 0 on a clean stop and 2, with one line on stderr, when the arguments or parameters are
    refused (see the module doc) before the node spins.
    """
    args = list(argv if argv is not None else sys.argv)
    name = _node_name(factory)
    refused = init_ros(name, args)
    if refused is not None:
        return refused
    node: Node | None = None
    try:
        try:
            node = factory()
            check_overrides(node)
            schedule_node(node)
        except START_ERRORS as exc:
            if STOP.requested or not rclpy.utilities.ok():  # stopped while the node was being built
                return 0
            return refuse(name, str(exc))
        except Exception:
            if STOP.requested or not rclpy.utilities.ok():  # stopped while the node was being built
                return 0
            raise
        # Everything built so far lives as long as the node: out of the collector's way, so that a
        # full collection in flight walks only what the callbacks allocate (tens of ms otherwise).
        gc.collect()
        gc.freeze()
        executor = MultiThreadedExecutor(num_threads=2) if multithreaded else SingleThreadedExecutor()
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except Exception:
            # rclpy shuts the context down from its own signal thread: an exception that spin raises
            # because the context went away under it (or a second signal's KeyboardInterrupt that lands
            # in a message conversion, which pybind11 turns into a RuntimeError "Unable to convert call
            # argument ...") is followed by that shutdown within a moment. That is the requested stop,
            # not a crash; any other exception still is one.
            if not shutdown_follows(SHUTDOWN_AFTER_SIGNAL_S):
                raise
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        STOP.cleaning_up()
        if node is not None:
            loop = getattr(getattr(node, "health", None), "loop", None)
            node.destroy_node()  # stops the node's own threads first (the sim's loop ticks until then)
            if loop is not None:
                loop.close()
        try_shutdown()
    return 0
