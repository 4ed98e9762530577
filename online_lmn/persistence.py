"""Versioned JSON files, written atomically (temporary file in the same folder, fsync, rename). No pickle.

Every file is a JSON object with ``format`` (what it holds) and ``version``; readers check both and name the file
in every error. The layouts of the two files a user keeps live here: the model (:func:`identifier_to_dict`) and
the online learner's state (:func:`online_state_to_dict`, which names its model by fingerprint).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from .exceptions import LMNError, ModelFileError

__all__ = ["JSONFile", "OnlineStateFile", "dump_json_atomic", "json_safe", "report_json", "load_json",
           "model_fingerprint", "MODEL_FORMAT", "identifier_to_dict", "identifier_from_dict", "online_state_to_dict",
           "online_state_from_dict", "dump_online_state", "load_online_state"]


class JSONFile:
    """``save(path)`` / ``load(path)`` for a class with ``to_dict()`` / ``from_dict(d, source)`` and the class
    attributes ``FILE_FORMAT`` and ``FILE_READS`` (the versions it reads): the one place models meet files."""

    FILE_FORMAT: str = ""
    FILE_READS: tuple = ()

    def save(self, path) -> None:
        """Write as versioned JSON, atomically."""
        dump_json_atomic(self.to_dict(), path)

    @classmethod
    def load(cls, path):
        """Read a file written by :meth:`save`; errors name the file and the problem."""
        return cls.from_dict(load_json(path, cls.FILE_FORMAT, cls.FILE_READS), source=str(path))


class OnlineStateFile:
    """``to_dict`` / ``from_dict`` / ``save`` / ``load`` of an online learner's state (the functions below): the
    state names its model by :func:`model_fingerprint` instead of embedding it, so loading needs the model."""

    def to_dict(self) -> dict:
        """The learned state as plain data (:func:`online_state_to_dict`)."""
        return online_state_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict, identifier=None, source: str = "<dict>"):
        """Inverse of :meth:`to_dict` (:func:`online_state_from_dict`)."""
        return online_state_from_dict(cls, d, identifier, source)

    def save(self, path) -> None:
        """The learned state as versioned JSON, atomically, with the model's fingerprint (not the model)."""
        dump_online_state(self, path)

    @classmethod
    def load(cls, path, identifier=None):
        """Resume from a state file; ``identifier`` must be the model it was learned on (its fingerprint is
        checked). Files of version 1, which embed their model, need none."""
        return load_online_state(cls, path, identifier)


def _finite_only(obj):
    """Reject NaN / inf before writing: JSON has no such numbers and a model must never contain them."""
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError("refusing to write a non-finite number")
    if isinstance(obj, dict):
        for v in obj.values():
            _finite_only(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _finite_only(v)


def json_safe(obj):
    """``obj`` with every NaN and inf float (numpy's too) as None: a report's JSON then has ``null`` where a figure is
    undefined (the NMSE of an output that never varied, a score of no rows), which every JSON parser reads; Python's
    own ``NaN`` and ``Infinity`` tokens are not JSON."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)) and not math.isfinite(obj):
        return None
    return obj


def report_json(obj, **kwargs) -> str:
    """A report as JSON text, ``null`` where a figure is undefined (:func:`json_safe`; ``kwargs`` to ``json.dumps``)."""
    return json.dumps(json_safe(obj), allow_nan=False, **kwargs)


def _umask() -> int:
    """The process's umask, read without changing it where the system tells (Linux), else set and restored."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def dump_json_atomic(obj: dict, path, *, allow_nan: bool = False) -> Path:
    """Write ``obj`` as JSON to ``path`` so that a crash leaves either the old or the new file, never half of one."""
    path = Path(path)
    if not allow_nan:
        _finite_only(obj)
    text = json.dumps(obj, indent=1, allow_nan=allow_nan)
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder: give the name of a file (in it, or elsewhere)")
    if not folder.is_dir():  # never create folders behind the caller's back (a typo would make a tree)
        raise FileNotFoundError(f"{path}: folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; the file gets what open() would give it
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:  # make the rename itself durable
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return path


def load_json(path, expected_format: str, supported_versions=(1,)) -> dict:
    """Read a versioned JSON file; raise :class:`ModelFileError` naming the file on any problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ModelFileError(f"{path}: cannot read: {err}") from err
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as err:
        raise ModelFileError(f"{path}: corrupt JSON at line {err.lineno}, column {err.colno}: {err.msg}") from err
    if not isinstance(obj, dict):
        raise ModelFileError(f"{path}: expected a JSON object, found {type(obj).__name__}")
    fmt = obj.get("format")
    if fmt != expected_format:
        raise ModelFileError(f"{path}: this is not an {expected_format} file (its \"format\" field is {fmt!r})")
    if obj.get("version") not in supported_versions:
        raise ModelFileError(f"{path}: {expected_format} version {obj.get('version')!r} is not supported "
                             f"(this online_lmn reads version(s) {list(supported_versions)})")
    return obj


# ---------------------------------------------------------------------------------------------- online state
ONLINE_FORMAT = "online_lmn.OnlineIdentifier"
ONLINE_VERSION = 6  # 3: the parallel model's estimates (online_lmn.parallel) and the ``training`` parameter;
# 4: ``training="both"`` and the free-run parameter set of the networks learned so (``free_run``); 5: covariance
# resetting (``reset_factor``, ``change_threshold``) and the change detector's state (``change``); 6: ``error="auto"``
# (a reader of version 5 would refuse the value; a file before it names its ``error`` and resumes with it)
ONLINE_READS = (1, 2, 3, 4, 5, 6)  # files before version 3 learned by equation error and resume so (the default
# ``training``); a reader of version 2 refuses version 3 by its number (it would not know ``training``), one of
# version 3 refuses version 4 (it would not know "both" and would drop the free-run set), one of version 4 refuses
# version 5 (unknown parameters); files before version 5 learned without resetting and resume so. A state may hold
# ``correction_var`` (the fed-back virtual-sensor corrections' error variances, online_lmn.observer); without it (a
# file before it; a reader before it drops it) a virtual sensor out at the save restarts its variance from 0
_LEAF_ARRAYS = ("theta_", "P_", "seed_trace_", "lambda_", "innovation_", "n_updates_")  # LeafEstimators.ARRAYS
_TICK_ARRAYS = ("validity_", "last_valid_", "last_estimate_")  # the online learner's own
_STATE_ARRAYS = _LEAF_ARRAYS + _TICK_ARRAYS


def _owner(online, key: str):
    return online.leaves_ if key in _LEAF_ARRAYS else online


MODEL_FORMAT = "online_lmn.VehicleIdentifier"
MODEL_VERSION = 6
MODEL_READS = (1, 2, 3, 4, 5, 6)  # version 1 files (no envelope, no training record) load with the physical envelope;
# version 3 may hold absolute-value regressors ("|ay(k)|") and outputs reading each other's same-tick value, which
# a reader of version 2 would misread: it refuses them by the version; version 4 adds the ``observer`` parameter and
# each output's virtual-sensor error variance (online_lmn.observer), which a reader of version 3 would refuse as
# an unknown parameter; files before it have none and run uncorrected; version 5 adds the ``mirror`` parameter
# (online_lmn.mirror), which a reader of version 4 would refuse as unknown; files before it were fitted without
# the mirror image and load with ``mirror=False``; version 6 adds the ``estimation`` parameter (global estimation
# of vx's leaves, online_lmn.wls.global_least_squares), which a reader of version 5 would refuse as unknown; files
# before it were estimated locally and load with ``estimation="local"``


def identifier_to_dict(ident) -> dict:
    """A fitted :class:`~online_lmn.identifier.VehicleIdentifier` as plain data: its hyperparameters, and per
    output the regressors, the network, the HBT history, the training report, the residual variance and the
    leaves' information matrices (the online learner's seed)."""
    from .regressors import resolve_regressors
    params = ident.get_params()
    if not isinstance(params["regressors"], str):
        params["regressors"] = {k: s.to_dict() for k, s in resolve_regressors(ident.regressors).items()}
    return {"format": MODEL_FORMAT, "version": MODEL_VERSION, "params": params, "max_lag": ident.max_lag_,
            "n_train": ident.n_train_, "n_drives": getattr(ident, "n_drives_", 1),
            "output_range": {o: list(r) for o, r in getattr(ident, "output_range_", {}).items()},
            "kinematic_band": dict(getattr(ident, "kinematic_band_", {})),
            "outputs": {name: {"regressors": ident.specs_[name].to_dict(), "network": net.to_dict(),
                               "history": ident.history_[name].as_dict() if name in ident.history_ else None,
                               "training": ident.training_report_.get(name),
                               "noise_var": ident.noise_var_.get(name),
                               "virtual_sensor_var": getattr(ident, "virtual_sensor_var_", {}).get(name),
                               "leaf_information": ident.leaf_information_[name].tolist()
                               if name in ident.leaf_information_ else None}
                        for name, net in ident.networks_.items()}}


def identifier_from_dict(cls, d: dict, source: str = "<dict>"):
    """Inverse of :func:`identifier_to_dict`; every failure is a :class:`ModelFileError` naming ``source``."""
    import numpy as np

    from .hbt import HBTHistory
    from .network import LocalModelNetwork
    from .regressors import RegressorSpec
    try:
        params = dict(d["params"])
        params.setdefault("mirror", False)  # a file before version 5 was fitted on its drives alone
        params.setdefault("estimation", "local")  # and one before version 6 estimated every leaf locally
        if isinstance(params["regressors"], dict):
            params["regressors"] = {k: RegressorSpec.from_dict(v) for k, v in params["regressors"].items()}
        obj = cls(**params)
        outputs = d["outputs"]
        obj.specs_ = {name: RegressorSpec.from_dict(o["regressors"]) for name, o in outputs.items()}
        obj.networks_ = {name: LocalModelNetwork.from_dict(o["network"], source=f"{source} [{name}]")
                         for name, o in outputs.items()}
        obj.max_lag_ = int(d["max_lag"])
        if d.get("output_range"):
            obj.output_range_ = {o: (float(r[0]), float(r[1])) for o, r in d["output_range"].items()}
        # a file written before the kinematic band has none: its estimates keep the envelope alone
        obj.kinematic_band_ = {o: float(w) for o, w in (d.get("kinematic_band") or {}).items()}
        obj.noise_var_ = {name: float(o["noise_var"]) for name, o in outputs.items() if o.get("noise_var") is not None}
        obj.virtual_sensor_var_ = {name: float(o["virtual_sensor_var"]) for name, o in outputs.items()
                                   if o.get("virtual_sensor_var") is not None}
        obj.leaf_information_ = {}
        for name, o in outputs.items():
            if o.get("leaf_information") is not None:
                net = obj.networks_[name]
                q = net.n_features + 1
                obj.leaf_information_[name] = np.asarray(o["leaf_information"], dtype=float).reshape(
                    net.n_leaves, q, q)
        obj.training_report_ = {name: o["training"] for name, o in outputs.items() if o.get("training")}
        obj.n_train_ = int(d.get("n_train", 0))
        obj.n_drives_ = int(d.get("n_drives", 1))
        # a file of an older version: what an online state learned on it names it by (model_fingerprint of the
        # model as that version wrote it), so that a state outlives the format's upgrades of its model
        old_version = d.get("version") != MODEL_VERSION
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"{source}: corrupt identifier: {type(err).__name__}: {err}") from err
    for name, net in obj.networks_.items():
        if net.n_features != len(obj.specs_[name].terms):
            raise ModelFileError(f"{source}: network {name!r} has {net.n_features} inputs but "
                                 f"{len(obj.specs_[name].terms)} regressors")
    obj.history_ = {name: HBTHistory.from_dict(o["history"]) for name, o in outputs.items() if o.get("history")}
    obj.fit_time_ = {}
    if old_version:  # with this model's own fingerprint now, to tell whether it was changed since
        obj.file_fingerprint_ = (_fingerprint(d), model_fingerprint(obj))
    return obj


def model_fingerprint(identifier) -> str:
    """sha256 of the model's canonical JSON: what an online state file names as the model it belongs to."""
    return _fingerprint(identifier.to_dict())


def _fingerprint(d: dict) -> str | None:
    try:
        text = json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError):
        return None
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _plain(a) -> list:
    import numpy as np
    return [None if isinstance(v, float) and not math.isfinite(v) else v for v in np.asarray(a).ravel().tolist()]


def online_state_to_dict(online) -> dict:
    """The learned state of an :class:`~online_lmn.online.OnlineIdentifier` as plain data.

    It names its model by :func:`model_fingerprint` instead of embedding it; its hyperparameters are kept
    (without the model) so a resumed learner continues exactly.
    """
    params = {k: v for k, v in online.get_params().items() if k != "identifier"}
    state = {k.rstrip("_"): _plain(getattr(_owner(online, k), k)) for k in _STATE_ARRAYS}
    lags, exc = online.lags_, online.excitation_
    state.update(history=_plain(lags.values), history_measured=_plain(lags.measured), filled=lags.filled,
                 input_mean=_plain(exc.mean_), input_var=_plain(exc.var_), input_seen=exc.seen_,
                 counters=dict(online.counters_), parallel=_plain(online.parallel_.estimates),
                 correction_var=_plain(online.correction_var_), last_t=online.last_t_)
    det = online.change_
    state["change"] = {"mean_square": _plain(det.mean_square_), "alarm": list(det.alarm_),
                       "recent": _plain(det.recent_), "position": det.position_}
    if online.free_run_leaves_ is not None:  # per network learned both ways: its leaves' rows, stacked layout
        free, slices = online.free_run_leaves_, online.stack_.leaf_slices
        state["free_run"] = {online.outputs[j]: {k.rstrip("_"): _plain(getattr(free, k)[slices[j]])
                                                 for k in _LEAF_ARRAYS} for j in online.both_}
    return {"format": ONLINE_FORMAT, "version": ONLINE_VERSION, "params": params,
            "model_sha256": model_fingerprint(online.identifier), "state": state}


def dump_online_state(online, path) -> Path:
    """:func:`online_state_to_dict` as versioned JSON, written atomically."""
    return dump_json_atomic(online_state_to_dict(online), path)


def load_online_state(cls, path, identifier=None):
    """Resume an online learner from :func:`dump_online_state`'s file; errors name the file and the problem."""
    return online_state_from_dict(cls, load_json(path, ONLINE_FORMAT, ONLINE_READS), identifier, str(path))


def _version_1_parameters(obj, arr) -> None:
    """theta, P and the trace bound of a version-1 state (natural order, padded) in the stacked layout."""
    import numpy as np
    stack, leaves = obj.stack_, obj.leaves_
    q1 = max(obj.identifier.networks_[o].n_features for o in obj.outputs) + 1
    theta = arr("theta", np.empty((stack.n_leaves, q1)))
    p = arr("P", np.empty((stack.n_leaves, q1, q1)))
    for k, o in enumerate(obj.outputs):
        qn, sl = obj.identifier.networks_[o].n_features + 1, stack.leaf_slices[k]
        leaves.theta_[sl] = stack.to_stacked(k, theta[sl, :qn])
        leaves.P_[sl] = stack.covariance_to_stacked(k, p[sl, :qn, :qn])
    leaves.seed_trace_ = arr("trace_max", leaves.seed_trace_) / obj.trace_factor


def online_state_from_dict(cls, d: dict, identifier=None, source: str = "<dict>"):
    """Inverse of :func:`online_state_to_dict`.

    ``identifier`` must be the model the state was learned on: a state of another model is refused. A version-1
    state embeds its model and needs none (given one, it must be the same model).
    """
    import numpy as np

    from .identifier import VehicleIdentifier
    try:
        params = dict(d["params"])
        if d["version"] == 1:
            embedded = VehicleIdentifier.from_dict(d["identifier"], source=source)
            if identifier is not None and model_fingerprint(identifier) != model_fingerprint(embedded):
                raise ModelFileError(f"{source}: this online state belongs to another model than the one given")
            identifier, want = embedded, None
        else:
            want = d["model_sha256"]
        if identifier is None:
            raise ModelFileError(f"{source}: an online state needs its model: OnlineIdentifier.load(path, model)")
        now = model_fingerprint(identifier)
        as_written, as_loaded = getattr(identifier, "file_fingerprint_", (None, None))
        if want is not None and want != now and not (want == as_written and now == as_loaded):
            raise ModelFileError(f"{source}: this online state was learned on another model (sha256 {want[:12]}..., "
                                 f"the given model is {now[:12]}...)")
        if d["version"] < 3:  # it learned by equation error: it resumes so, whatever the default now
            params.setdefault("training", "one-step")
        if d["version"] < 5:  # it learned without covariance resetting: it resumes so
            params.setdefault("reset_factor", 1.0)
        obj = cls(identifier, **params)
        st = d["state"]

        def arr(key, like, dtype=float, within=None):
            vals = [math.nan if v is None else v for v in (st if within is None else within)[key]]
            a = np.asarray(vals, dtype=dtype)
            if a.size != np.size(like):
                raise ValueError(f"state {key!r} has {a.size} values, expected {np.size(like)}")
            return a.reshape(np.shape(like))
        for k in _STATE_ARRAYS:
            key = k.rstrip("_")
            if d["version"] == 1 and key in ("theta", "P", "seed_trace"):
                continue
            owner = _owner(obj, k)
            setattr(owner, k, arr(key, getattr(owner, k), np.int64 if k == "n_updates_" else float))
        if d["version"] == 1:  # natural parameter order padded to the widest network, the bound itself kept
            _version_1_parameters(obj, arr)
        obj.lags_.values = arr("history", obj.lags_.values)
        obj.lags_.measured = arr("history_measured" if d["version"] > 1 else "history_ok", obj.lags_.measured, bool)
        obj.lags_.filled = int(st["filled"])
        obj.excitation_.mean_ = arr("input_mean", obj.excitation_.mean_)
        obj.excitation_.var_ = arr("input_var", obj.excitation_.var_)
        obj.excitation_.seen_ = bool(st["input_seen"])
        obj.counters_ = dict(obj.counters_, **{k: int(v) for k, v in st["counters"].items()})
        if d["version"] >= 3:
            obj.parallel_.estimates = arr("parallel", obj.parallel_.estimates)
        if st.get("last_t") is not None:  # (the time of the last sample that carried one; older files: none)
            last_t = float(st["last_t"])
            if not math.isfinite(last_t):
                raise ValueError(f"state 'last_t' must be a finite time or null, got {st['last_t']!r}")
            obj.last_t_ = last_t
        if "correction_var" in st:
            var = arr("correction_var", obj.correction_var_)
            if not np.all(var >= 0.0):  # (NaN fails too)
                raise ValueError(f"state 'correction_var' must hold variances >= 0, got {st['correction_var']!r}")
            obj.correction_var_ = var.tolist()
        if d["version"] >= 5:
            det, change = obj.change_, st["change"]
            det.mean_square_ = arr("mean_square", det.mean_square_, within=change).tolist()
            if not all(isinstance(v, bool) for v in change["alarm"]):  # (a null would read as True)
                raise ValueError(f"state 'change' alarm must hold true/false values, got {change['alarm']!r}")
            det.alarm_ = arr("alarm", det.alarm_, bool, change).tolist()
            recent = arr("recent", det.recent_, within=change)  # (inf, before the first ticks, is written null)
            det.recent_ = np.where(np.isnan(recent), math.inf, recent).tolist()
            det.position_ = int(change["position"])
            if not 0 <= det.position_ < det.window:
                raise ValueError(f"state 'change' position {det.position_} outside the window of {det.window}")
        free = obj.free_run_leaves_
        if free is not None:  # training "both": version 4 on (before it, no file learned so)
            for j in obj.both_:
                sl, rows = obj.stack_.leaf_slices[j], st["free_run"][obj.outputs[j]]
                for k in _LEAF_ARRAYS:
                    a = getattr(free, k)
                    a[sl] = arr(k.rstrip("_"), a[sl], a.dtype, rows)
            free.refresh()
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError, LMNError) as err:
        raise ModelFileError(f"{source}: corrupt online state: {type(err).__name__}: {err}") from err
    arrays = [("theta", obj.leaves_.theta_), ("P", obj.leaves_.P_), ("history", obj.lags_.values),
              ("input_var", obj.excitation_.var_)]
    if obj.free_run_leaves_ is not None:
        arrays += [("free_run theta", obj.free_run_leaves_.theta_), ("free_run P", obj.free_run_leaves_.P_)]
    arrays.append(("change mean_square", np.asarray(obj.change_.mean_square_)))
    bad = [k for k, a in arrays if not np.all(np.isfinite(a))]
    if bad:
        raise ModelFileError(f"{source}: corrupt online state: non-finite values in {bad}")
    return obj
