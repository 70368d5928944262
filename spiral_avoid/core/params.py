"""Parameter schema and loader for ``params/*.yaml`` (ROS 2 ``node: ros__parameters:`` layout).

The YAML files hold the values; this module holds what each key means: its type, its valid range,
its unit and whether it may change in flight. Nodes turn the same specs into ROS parameter
descriptors, and the in-process simulator and campaign read the same files through
:func:`load_params`, so the graph and the campaign cannot disagree.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from spiral_avoid.core.errors import ParameterError
from spiral_avoid.core.rates import steady_rate_std

ParamValue = bool | int | float | str | list[float]

WILDCARD = "/**"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: type (``float``, ``int``, ``bool``, ``str`` or ``float_list``), range, unit."""

    kind: str
    lo: float | None = None
    hi: float | None = None
    unit: str = ""
    doc: str = ""
    read_only: bool = True
    length: int | None = None


def _f(lo: float | None, hi: float | None, unit: str, doc: str, *, read_only: bool = True) -> ParamSpec:
    return ParamSpec("float", lo, hi, unit, doc, read_only)


COMMON: dict[str, ParamSpec] = {
    "control_period_s": _f(1e-3, 1.0, "s", "T_s, VPC and supervisor period"),
    "image_period_s": _f(1e-3, 10.0, "s", "T_i, camera frame period"),
    "forward_speed_mps": _f(0.0, 50.0, "m/s", "v, forward speed held by the velocity loop"),
    "mass_kg": _f(0.01, 100.0, "kg", "vehicle mass used by the VPC model and the simulator"),
    "gravity_mps2": _f(0.0, 20.0, "m/s^2", "g"),
    "yaw_rate_lag_per_s": _f(0.01, 100.0, "1/s", "first-order yaw-rate lag of eq. (23)"),
    "feature_bound_rad": _f(1e-6, 1.0, "rad", "vs_s, the feature uncertainty: the rate filter's measurement "
                            "noise std and, with vs_sdot, eta"),
    "rate_bound_radps": _f(1e-6, 10.0, "rad/s", "vs_sdot, the feature-rate uncertainty: the decision-rate std at "
                           "which the decision is taken and, with vs_s, eta"),
}

ONE_VALUE_KEYS = ("feature_bound_rad", "rate_bound_radps")
"""The paper's uncertainty bounds vs_s and vs_sdot: one assumption shared by the feature filter (its noise,
when it is ready) and the decision (eta = vs_s * vs_sdot), so every node section must have the same value
(:func:`load_params` refuses a file that gives one node another)."""

REMOVED_KEYS = {
    "feature_noise_std_rad": "feature_bound_rad",
    "ready_rate_std_radps": "rate_bound_radps",
}
"""Keys of earlier versions that are now one common key: old name -> the key under ``/**`` that replaced it."""


def removed_hint(key: str) -> str:
    """'' or, for a key of :data:`REMOVED_KEYS`, the sentence saying what replaced it."""
    new = REMOVED_KEYS.get(key)
    return f" ('{key}' is now '{new}' under '/**', shared by every node)" if new else ""

SCHEMA: dict[str, dict[str, ParamSpec]] = {
    "feature_ingest": {
        "rate_process_noise": _f(1e-9, 100.0, "rad^2/s^3", "rate filter white-acceleration PSD"),
        "max_frame_gap_s": _f(0.0, 60.0, "s", "gap after which the rate filter restarts"),
        "min_frames_for_rate": ParamSpec("int", 2, 100, "frames", "frames before rates are trusted"),
        "decision_process_noise": _f(1e-9, 100.0, "rad^2/s^3", "slow (decision) rate filter PSD"),
        "size_noise_std": _f(1e-6, 1.0, "", "std of ln(angular size) per frame (expansion-rate filter)"),
        "size_process_noise": _f(1e-9, 100.0, "1/s^3", "expansion-rate filter PSD on ln(angular size)"),
    },
    "avoidance_decision": {
        "sigma_offset_rad": _f(0.0, math.pi / 2, "rad", "sigma_o*, Algorithm 1 offset"),
        "head_on_half_angle_rad": _f(0.0, math.pi / 2, "rad", "|gamma| counted as head-on"),
        "overtaking_cue": ParamSpec(
            "str", doc="truth | image: in-process runs decide with the sim's ground truth or the image cue "
            "(spiral_avoid.core.image_cue); the node graph always uses the image cue"
        ),
        "overtaking_override": ParamSpec(
            "bool", doc="decide with the manual 'overtaking' value instead of the cue; read at k_d", read_only=False
        ),
        "overtaking": ParamSpec(
            "bool", doc="manual overtaking cue, used only when overtaking_override is true; read at k_d",
            read_only=False,
        ),
        "nominal_intruder_size_m": _f(
            1e-3, 100.0, "m", "nominal intruder size: scales the range of the image cue's heading estimate only"
        ),
        "overtaking_expansion_sigmas": _f(
            0.0, 100.0, "", "image cue: closing needs an expansion rate above this many of its std"
        ),
    },
    "vpc_controller": {
        "horizon": ParamSpec("int", 1, 100, "steps", "N, prediction horizon"),
        "q_weights": ParamSpec("float_list", 0.0, 1e6, "", "diag(Q)", True, 2),
        "r_weights": ParamSpec("float_list", 0.0, 1e6, "", "diag(R)", True, 2),
        "p_weights": ParamSpec("float_list", 0.0, 1e6, "", "diag(P)", True, 2),
        "reference_range_m": _f(0.01, 1e4, "m", "r*, fixed range in the VPC model"),
        "thrust_min_n": _f(0.0, 1e3, "N", "F lower bound"),
        "thrust_max_n": _f(0.0, 1e3, "N", "F upper bound"),
        "yaw_rate_cmd_max_radps": _f(0.0, 10.0, "rad/s", "|Omega| bound"),
        "sigma_min_rad": _f(0.0, math.pi, "rad", "sigma lower bound"),
        "sigma_max_rad": _f(0.0, math.pi, "rad", "sigma upper bound"),
        "vertical_speed_max_mps": _f(0.0, 100.0, "m/s", "|z_dot| bound"),
        "heading_max_rad": _f(0.0, 100.0, "rad", "|psi| bound"),
        "yaw_rate_max_radps": _f(0.0, 10.0, "rad/s", "|omega| bound"),
        "max_sqp_iterations": ParamSpec("int", 1, 1000, "", "SQP iteration cap per solve"),
    },
    "resolution_supervisor": {
        "lambda": _f(0.0, 1e6, "", "heading weight of eq. (32)"),
        "epsilon": _f(0.0, 1e6, "", "stopping threshold on J_psi*"),
        "vertical_rate_gain_per_s": _f(0.0, 100.0, "1/s", "regular-control vertical-rate gain"),
        "vertical_rate_integral_gain_per_s2": _f(0.0, 100.0, "1/s^2", "regular-control altitude (integral) gain"),
        "heading_gain_per_s": _f(0.0, 100.0, "1/s", "regular-control heading-hold gain"),
        # guarded mode (spiral_avoid.core.guard), beyond the paper; in-process only, the node refuses it
        "guard_enabled": ParamSpec("bool", doc="guarded mode (beyond the paper): hold stops, re-decide"),
        "guard_miss_sizes": _f(0.0, 1e3, "sizes", "guard: collision course while the predicted miss <= this"),
        "guard_expansion_sigmas": _f(0.0, 100.0, "", "guard: growing size while expansion rate > n std"),
        "guard_confirm_sigmas": _f(0.0, 100.0, "", "guard: confirmed while the miss n std pessimistic is within it"),
        "guard_window_s": _f(0.2, 60.0, "s", "guard: window of the world-frame LOS-rate fit"),
        "guard_confirm_s": _f(0.0, 60.0, "s", "guard: time a collision course must persist before a re-decision"),
        "guard_settle_s": _f(0.0, 600.0, "s", "guard: age of a decision before a persisting course re-decides"),
        "guard_max_redecisions": ParamSpec("int", 0, 100, "", "guard: re-decisions per encounter at most"),
        "guard_receding_stop_s": _f(0.0, 600.0, "s", "guard: stop once the size has shrunk this long (0 = off)"),
        "guard_avoiding_action": ParamSpec("str", doc="guard: confirmed course while avoiding: redecide|regular|none"),
        "guard_hold_vertical_speed_mps": _f(0.0, 100.0, "m/s", "guard: a stop is held only while |z_dot| <= this"),
    },
    "quadrotor_sim": {
        # plant (spiral_avoid.sim.plant)
        "substep_rate_hz": _f(1.0, 1e5, "Hz", "plant integration (substep) rate"),
        "thrust_delay_s": _f(0.0, 1.0, "s", "transport delay of the thrust command"),
        "yaw_rate_cmd_delay_s": _f(0.0, 1.0, "s", "transport delay of the yaw-rate command"),
        "motor_time_constant_s": _f(0.0, 1.0, "s", "first-order thrust (motor) lag, 0 = none"),
        "attitude_time_constant_s": _f(0.0, 5.0, "s", "first-order roll/pitch response"),
        "velocity_kp_per_s": _f(0.0, 100.0, "1/s", "velocity loop proportional gain"),
        "velocity_ki_per_s2": _f(0.0, 100.0, "1/s^2", "velocity loop integral gain"),
        "max_tilt_rad": _f(0.0, 1.5, "rad", "roll/pitch command limit of the velocity loop"),
        "horizontal_drag_per_s": _f(0.0, 10.0, "1/s", "linear drag / mass, horizontal"),
        "vertical_drag_per_s": _f(0.0, 10.0, "1/s", "linear drag / mass, vertical"),
        "max_thrust_n": _f(0.0, 1e3, "N", "physical thrust limit of the plant"),
        "turbulence_enabled": ParamSpec("bool", doc="turbulence w_g on/off"),
        "turbulence_scale": _f(0.0, 10.0, "", "gain on w_g ~ N(0, I3) rad/s"),
        "wind_enabled": ParamSpec("bool", doc="ambient wind w_a on/off"),
        "wind_std_mps": _f(0.0, 20.0, "m/s", "std of each axis of w_a, drawn once per encounter"),
        "actuation_noise_enabled": ParamSpec("bool", doc="actuation noise q_c on/off"),
        "actuation_noise_std": ParamSpec(
            "float_list", 0.0, 10.0, "N, rad/s", "std of q_c on [F, Omega]", True, 2
        ),
        # camera (spiral_avoid.sim.camera)
        "camera_feature_noise_std_rad": _f(0.0, 1.0, "rad", "std of q_s on sigma and gamma"),
        "feature_noise_enabled": ParamSpec("bool", doc="feature noise q_s on/off"),
        "camera_mount_rpy_rad": ParamSpec(
            "float_list", -math.pi, math.pi, "rad", "camera->body roll, pitch, yaw", True, 3
        ),
        "intruder_size_m": _f(1e-3, 100.0, "m", "physical size the camera renders the angular size from"),
        "camera_size_noise_std": _f(0.0, 1.0, "", "relative (log-normal) std of the apparent angular size"),
        # encounters (spiral_avoid.sim.encounters)
        "encounter_model": ParamSpec("str", doc="level | level-speed | per-axis-3d (sim.encounters)"),
        "t_cpa_min_s": _f(0.0, 1e4, "s", "time to closest approach, lower bound"),
        "t_cpa_max_s": _f(0.0, 1e4, "s", "time to closest approach, upper bound"),
        "r0_min_m": _f(0.0, 1e4, "m", "initial range, lower bound"),
        "r0_max_m": _f(0.0, 1e4, "m", "initial range, upper bound"),
        "intruder_speed_max_mps": _f(0.0, 100.0, "m/s", "intruder speed bound (per NED axis in per-axis-3d)"),
        "miss_distance_min_m": _f(0.0, 1e3, "m", "non-collision miss distance, lower bound"),
        "miss_distance_max_m": _f(0.0, 1e3, "m", "non-collision miss distance, upper bound"),
        "duration_margin_s": _f(0.0, 1e4, "s", "run length after t_cpa"),
        "own_initial_position_ned_m": ParamSpec(
            "float_list", -1e6, 1e6, "m", "own start position NED", True, 3
        ),
        "own_initial_heading_rad": _f(-math.pi, math.pi, "rad", "own start heading"),
    },
}

@dataclass(frozen=True)
class CrossCheck:
    """A rule between parameters of one node: ``holds(*values of keys)`` must be true."""

    keys: tuple[str, ...]
    holds: Callable[..., bool]
    rule: str
    explain: Callable[..., str] | None = None
    """Optional: the values' consequence in words, appended to the refusal."""


CROSS_CHECKS: tuple[CrossCheck, ...] = (
    CrossCheck(("thrust_min_n", "thrust_max_n"), lambda lo, hi: lo < hi, "thrust_min_n < thrust_max_n"),
    CrossCheck(("sigma_min_rad", "sigma_max_rad"), lambda lo, hi: 0.0 < lo < hi < math.pi,
               "0 < sigma_min_rad < sigma_max_rad < pi (eq. 25 is singular at the poles)"),
    CrossCheck(("yaw_rate_lag_per_s", "control_period_s"), lambda lag, ts: lag * ts <= 1.0,
               "yaw_rate_lag_per_s * control_period_s <= 1 (the explicit Euler step of eq. 23 would overshoot)"),
    CrossCheck(("q_weights",), lambda q: min(q) > 0.0, "both q_weights > 0 (Q positive definite)"),
    CrossCheck(("t_cpa_min_s", "t_cpa_max_s"), lambda lo, hi: lo <= hi, "t_cpa_min_s <= t_cpa_max_s"),
    CrossCheck(("r0_min_m", "r0_max_m"), lambda lo, hi: lo < hi, "r0_min_m < r0_max_m"),
    CrossCheck(("miss_distance_min_m", "miss_distance_max_m"), lambda lo, hi: lo <= hi,
               "miss_distance_min_m <= miss_distance_max_m"),
    CrossCheck(("rate_bound_radps", "feature_bound_rad", "decision_process_noise", "image_period_s"),
               lambda rb, fb, q, ti: rb > steady_rate_std(fb, q, ti),
               "rate_bound_radps > the decision-rate std the feature filter settles at with feature_bound_rad, "
               "decision_process_noise and image_period_s",
               lambda rb, fb, q, ti: f"it settles at {steady_rate_std(fb, q, ti):.4g} rad/s, so it would never be "
               "ready and the decision never taken"),
)
"""Rules between parameters that each value's own range cannot express. Checked by :func:`load_params`
on every node section and by each node executable on the values it declared, before it starts."""


def cross_check(where: str, values: Mapping[str, Any]) -> None:
    """Check :data:`CROSS_CHECKS` on ``values`` (rules whose keys are all present); raises
    :class:`ParameterError` naming ``where``, the rule and the values."""
    for check in CROSS_CHECKS:
        if not all(k in values for k in check.keys):
            continue
        args = [values[k] for k in check.keys]
        try:
            ok = bool(check.holds(*args))
        except (TypeError, ValueError):  # a value of the wrong type: its own check reports it
            continue
        if not ok:
            given = ", ".join(f"{k}={v!r}" for k, v in zip(check.keys, args, strict=True))
            why = f": {check.explain(*args)}" if check.explain is not None else ""
            raise ParameterError(f"{where}: parameters must satisfy {check.rule} (got {given}){why}")


DEFAULT_PARAMS_DIR = Path(__file__).resolve().parents[2] / "params"


def params_dir() -> Path:
    """Directory of the default parameter files: the source tree's, else the installed share."""
    if DEFAULT_PARAMS_DIR.is_dir():
        return DEFAULT_PARAMS_DIR
    try:  # installed with colcon: share/spiral_avoid/params
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("spiral_avoid")) / "params"
    except Exception as exc:  # any failure means "not installed"
        raise ParameterError(f"cannot find the params directory (looked in {DEFAULT_PARAMS_DIR})") from exc


def spec_for(node: str, key: str, schema: Mapping[str, Mapping[str, ParamSpec]] | None = None) -> ParamSpec | None:
    """The spec of ``key`` for ``node`` (node-specific first, then the common keys)."""
    table = (schema or SCHEMA).get(node, {})
    return table.get(key) or COMMON.get(key)


def validate_value(where: str, key: str, value: Any, spec: ParamSpec) -> ParamValue:
    """Check one value against its spec; returns it converted, or raises naming ``where`` and ``key``."""

    def bad(msg: str) -> ParameterError:
        return ParameterError(f"{where}: parameter '{key}' {msg} (got {value!r})")

    if spec.kind == "bool":
        if not isinstance(value, bool):
            raise bad("must be a bool")
        return value
    if spec.kind == "str":
        if not isinstance(value, str):
            raise bad("must be a string")
        return value
    if spec.kind == "float_list":
        if not isinstance(value, list | tuple) or any(isinstance(v, bool) for v in value):
            raise bad("must be a list of numbers")
        try:
            out = [float(v) for v in value]
        except (TypeError, ValueError) as exc:
            raise bad("must be a list of numbers") from exc
        if spec.length is not None and len(out) != spec.length:
            raise bad(f"must have {spec.length} elements")
        for v in out:
            _check_range(bad, v, spec)
        return out
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise bad(f"must be a{'n integer' if spec.kind == 'int' else ' number'}")
    if spec.kind == "int":
        if isinstance(value, float) and not value.is_integer():
            raise bad("must be an integer")
        iv = int(value)
        _check_range(bad, float(iv), spec)
        return iv
    fv = float(value)
    _check_range(bad, fv, spec)
    return fv


def check_ros_type(where: str, key: str, value: Any, spec: ParamSpec) -> None:
    """Refuse a file value whose YAML type is not the ROS type of its parameter, as a node does.

    :func:`validate_value` converts ``10.0`` for an integer and ``1`` for a float, as the in-process
    tools may; ROS does not: a node declaring ``horizon`` (INTEGER) refuses ``horizon: 10.0`` (DOUBLE),
    one declaring ``epsilon`` (DOUBLE) refuses ``epsilon: 1`` (INTEGER), and ``[1, 2]`` is an
    INTEGER_ARRAY, not a DOUBLE_ARRAY. Raises :class:`ParameterError` naming ``where`` and ``key``.
    """
    kinds = {"int": "an integer (ROS INTEGER: no decimal point)", "float": "a floating-point number (ROS DOUBLE: "
             "write 1.0, not 1)", "float_list": "a list of floating-point numbers (ROS DOUBLE_ARRAY: write 1.0, not 1)"}
    if spec.kind == "int":
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif spec.kind == "float":
        ok = isinstance(value, float)
    elif spec.kind == "float_list":
        ok = isinstance(value, list) and all(isinstance(v, float) for v in value)
    else:
        return  # bool and str: validate_value checks the type exactly already
    if not ok:
        raise ParameterError(f"{where}: parameter '{key}' must be {kinds[spec.kind]} (got {value!r})")


def _one_line(exc: yaml.YAMLError) -> str:
    """A PyYAML error (several lines) as one line: what and where."""
    problem = getattr(exc, "problem", None)
    mark = getattr(exc, "problem_mark", None)
    if problem and mark is not None:
        return f"{problem} at line {mark.line + 1}, column {mark.column + 1}"
    return " ".join(str(exc).split())


def _check_range(bad: Any, v: float, spec: ParamSpec) -> None:
    if not math.isfinite(v):
        raise bad("must be finite")
    if spec.lo is not None and v < spec.lo:
        raise bad(f"must be >= {spec.lo:g} {spec.unit}".rstrip())
    if spec.hi is not None and v > spec.hi:
        raise bad(f"must be <= {spec.hi:g} {spec.unit}".rstrip())


def load_params(  # noqa: C901 (over the size limits: to be split)
    paths: Iterable[Path | str] | None = None,
    *,
    schema: Mapping[str, Mapping[str, ParamSpec]] | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    local: Mapping[str, Mapping[str, ParamSpec]] | None = None,
    ros_types: bool = False,
) -> dict[str, dict[str, Any]]:
    """Load and validate parameter files; returns ``{node: {key: value}}`` with ``/**`` merged in.

    Every key must be known to the schema and every schema key must be given: an unknown key, a
    missing key, a wrong type or an out-of-range value raises :class:`ParameterError` naming the
    file, the node and the key. ``overrides`` (``{node: {key: value}}``) are applied last.
    ``local`` (``{node: {key: spec}}``, e.g. :func:`spiral_avoid.core.local_params.file_local_specs`)
    names the keys nodes declare themselves: a file may give them too (checked the same way; under
    ``/**`` only a key every node declares alike), but they are not returned (the node reads them).
    ``ros_types``: also refuse file values whose YAML type a ROS node would refuse (:func:`check_ros_type`),
    for files that go to nodes as ``--params-file``. A file that cannot be read, is not UTF-8 or not
    YAML raises :class:`ParameterError` too, with a one-line message.
    """
    table = schema or SCHEMA
    own = local or {}
    files = [Path(p) for p in paths] if paths is not None else sorted(params_dir().glob("*.yaml"))
    if not files:
        raise ParameterError("no parameter files given")
    common: dict[str, ParamValue] = {}
    nodes: dict[str, dict[str, ParamValue]] = {}
    for path in files:
        try:
            doc = yaml.safe_load(path.read_text(encoding="utf-8"))
        except UnicodeDecodeError as exc:
            raise ParameterError(f"{path}: not UTF-8 text (byte {exc.start} cannot be decoded)") from exc
        except OSError as exc:
            raise ParameterError(f"{path}: cannot read parameter file ({exc.strerror})") from exc
        except yaml.YAMLError as exc:
            raise ParameterError(f"{path}: not valid YAML ({_one_line(exc)})") from exc
        if doc is None:
            continue
        if not isinstance(doc, dict):
            raise ParameterError(f"{path}: top level must be a mapping of node names")
        for node, body in doc.items():
            if not isinstance(body, dict) or set(body) != {"ros__parameters"}:
                raise ParameterError(f"{path}: node '{node}' must hold exactly 'ros__parameters'")
            values = body["ros__parameters"] or {}
            if not isinstance(values, dict):
                raise ParameterError(f"{path}: '{node}.ros__parameters' must be a mapping")
            if node != WILDCARD and node not in table and node not in own:
                known = ", ".join(sorted(set(table) | set(own)))
                raise ParameterError(f"{path}: unknown node '{node}' (known: {known})")
            target = common if node == WILDCARD else nodes.setdefault(node, {})
            for key, value in values.items():
                spec = COMMON.get(key) if node == WILDCARD else spec_for(node, key, table)
                if spec is not None and (node == WILDCARD or node in table):
                    if ros_types:
                        check_ros_type(f"{path}: {node}", key, value, spec)
                    target[key] = validate_value(f"{path}: {node}", key, value, spec)
                    continue
                own_spec = _own_spec(own, node, key)
                if own_spec is None and node == WILDCARD and own and any(key in t for t in own.values()):
                    raise ParameterError(f"{path}: parameter '{key}' is not one every node has: give it under "
                                         "the section of the node(s) it is for, not '/**'")
                if own_spec is None:
                    raise ParameterError(f"{path}: unknown parameter '{key}' for node '{node}'{removed_hint(key)}")
                if ros_types:
                    check_ros_type(f"{path}: {node}", key, value, own_spec)
                validate_value(f"{path}: {node}", key, value, own_spec)
    for node, extra in (overrides or {}).items():
        if node not in table:
            raise ParameterError(f"override: unknown node '{node}'")
        for key, value in extra.items():
            spec = spec_for(node, key, table)
            if spec is None:
                raise ParameterError(f"override: unknown parameter '{key}' for node '{node}'{removed_hint(key)}")
            nodes.setdefault(node, {})[key] = validate_value(f"override: {node}", key, value, spec)
    result: dict[str, dict[str, Any]] = {}
    for node, specs in table.items():
        merged = {**common, **nodes.get(node, {})}
        missing = sorted((set(specs) | set(COMMON)) - set(merged))
        if missing:
            raise ParameterError(f"node '{node}': missing parameter(s) {', '.join(missing)}")
        cross_check(f"node '{node}'", merged)
        result[node] = merged
    check_one_value(result)
    return result


def check_one_value(params: Mapping[str, Mapping[str, Any]]) -> None:
    """Every node section has the same value of each :data:`ONE_VALUE_KEYS` key; raises :class:`ParameterError`."""
    for key in ONE_VALUE_KEYS:
        values = {node: section[key] for node, section in params.items() if key in section}
        if len(set(values.values())) > 1:
            given = ", ".join(f"{node} {v!r}" for node, v in sorted(values.items()))
            raise ParameterError(f"parameter '{key}' must be the same for every node (it is one assumption of the "
                                 f"feature filter and the decision): give it once under '/**' (got {given})")


def _own_spec(own: Mapping[str, Mapping[str, ParamSpec]], node: str, key: str) -> ParamSpec | None:
    """The spec of ``key`` that ``node`` declares itself; for ``/**``, one only if every node declares
    ``key`` with the same spec (``use_sim_time``, the run-time keys, ``diagnostics_period_s``)."""
    if node != WILDCARD:
        return own.get(node, {}).get(key)
    specs = [table.get(key) for table in own.values()]
    first = specs[0] if specs else None
    return first if first is not None and all(s == first for s in specs) else None
