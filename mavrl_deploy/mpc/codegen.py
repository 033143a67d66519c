"""The compiled RTI: C code generation, a cache on disk keyed by the problem, ctypes."""

from __future__ import annotations

import ctypes
import dataclasses
import hashlib
import logging
import os
import platform
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mavrl_deploy.config import AirframeConfig, MpcConfig
from mavrl_deploy.mpc.layout import MODEL_VERSION
from mavrl_deploy.mpc.problem import MpcProblem, import_casadi

log = logging.getLogger(__name__)

# --- compiled RTI: C code generation, a cache on disk, ctypes -----------------------------------------


def _cache_root() -> Path:
    env = os.environ.get("MAVRL_CACHE_DIR")
    if env:
        return Path(env) / "mpc"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mavrl" / "mpc"


def cache_problem(path: Path, what: str) -> str | None:
    """Why `path` may not hold code we load with ctypes (None if it may): it must belong to this user or root
    and be writable by nobody else, or another user could swap the library the flight loop calls."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    except OSError as exc:
        return f"cannot inspect {what} {path}: {exc.strerror}"
    if hasattr(os, "getuid") and st.st_uid not in (0, os.getuid()):
        return f"{what} {path} is owned by uid {st.st_uid}, not by this user (uid {os.getuid()}) or root"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return (f"{what} {path} is writable by other users (mode {stat.S_IMODE(st.st_mode):04o}); "
                f"run `chmod go-w {path}`")
    return None


# MpcConfig fields that only the Python side of a tick reads, and airframe fields the MPC does not use (the
# thrust curve comes from hover_thrust and thrust_to_weight): changing them needs no new code.
_RUNTIME_ONLY_FIELDS = frozenset({"solve_deadline_ms", "reference_period_s", "codegen", "fallback_attitude_gain_per_s"})
_UNUSED_AIRFRAME_FIELDS = frozenset({"thrust_curve_quadratic", "radius_m"})


def problem_key(airframe: AirframeConfig, mpc: MpcConfig) -> str:
    """Hash of everything the generated code depends on: configuration, this module, CasADi, the platform."""
    ca = import_casadi()
    h = hashlib.sha256()
    h.update(repr(sorted((k, v) for k, v in dataclasses.asdict(airframe).items() if k not in _UNUSED_AIRFRAME_FIELDS)).encode())
    h.update(repr(sorted((k, v) for k, v in dataclasses.asdict(mpc).items() if k not in _RUNTIME_ONLY_FIELDS)).encode())
    h.update(MODEL_VERSION.encode())
    h.update(Path(__file__).read_bytes())
    h.update(ca.__version__.encode())
    h.update(f"{platform.machine()} {sys.platform}".encode())
    return h.hexdigest()[:20]


def _patch_hpipm_source(src: str) -> str | None:
    """CasADi 3.7's HPIPM code generator leaves some d_ocp_qp_ipm_arg fields (dual_gap_max, lam0_min, t0_min,
    t0_init, update_fact_exit) uninitialised: give them HPIPM's own defaults before CasADi's values are set."""
    marker = "  p.hpipm_options.mu0 = "
    if "hpipm_options" not in src:
        return src
    if src.count(marker) < 1:
        return None
    return src.replace(marker, "  d_ocp_qp_ipm_arg_set_default(SPEED_ABS, &p.hpipm_options);\n" + marker)


def _compile(func, so_path: Path) -> str | None:
    """Generate C for `func` and build a shared object at so_path; returns an error text or None."""
    ca = import_casadi()
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return "no C compiler (gcc/cc) on PATH"
    casadi_dir = Path(ca.__file__).resolve().parent
    so_path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=so_path.parent) as tmp:
        gen = ca.CodeGenerator(f"{func.name()}.c")
        gen.add(func)
        src_path = Path(gen.generate(f"{tmp}{os.sep}"))  # a prefix: no chdir, which other threads would feel
        src = _patch_hpipm_source(src_path.read_text())
        if src is None:
            return "unrecognised HPIPM code from this CasADi version"
        src_path.write_text(src)
        # HPIPM and BLASFEO ship inside the casadi wheel; rpath finds them there at load time.
        libs = ["-lhpipm", "-lblasfeo"] if "hpipm" in src else []
        out = Path(tmp) / "rti.so"
        cmd = [cc, "-O2", "-fPIC", "-shared", str(src_path), "-o", str(out), f"-I{casadi_dir / 'include'}",
               f"-L{casadi_dir}", *libs, f"-Wl,-rpath,{casadi_dir}", "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.TimeoutExpired) as exc:
            return f"{cc} failed: {exc}"
        if proc.returncode != 0:
            return f"{cc} exit {proc.returncode}: {proc.stderr.strip()[-500:]}"
        os.replace(out, so_path)  # atomic: a concurrent process sees either no file or a whole one
    return None


_c_real_p = ctypes.POINTER(ctypes.c_double)


class CompiledRti:
    """ctypes binding of the generated function; inputs and outputs are numpy arrays bound once."""

    def __init__(self, so_path: Path, name: str, in_shapes: list[tuple[int, ...]], out_sizes: list[int]) -> None:
        self._lib = ctypes.CDLL(str(so_path))
        lib = self._lib
        if getattr(lib, f"{name}_casadi_int_size")() != 8 or getattr(lib, f"{name}_casadi_real_size")() != 8:
            raise RuntimeError(f"{so_path}: unexpected casadi_int/casadi_real sizes")
        self._f = getattr(lib, name)
        self._f.restype = ctypes.c_int
        self._f.argtypes = [ctypes.POINTER(_c_real_p), ctypes.POINTER(_c_real_p), ctypes.POINTER(ctypes.c_longlong),
                            _c_real_p, ctypes.c_int]
        sz = [ctypes.c_longlong() for _ in range(4)]
        getattr(lib, f"{name}_work")(*[ctypes.byref(s) for s in sz])
        n_arg, n_res, n_iw, n_w = (int(s.value) for s in sz)
        getattr(lib, f"{name}_incref")()
        self._decref = getattr(lib, f"{name}_decref")
        checkout = getattr(lib, f"{name}_checkout")
        checkout.restype = ctypes.c_int
        self._release = getattr(lib, f"{name}_release")
        self._mem = checkout()
        self.inputs = [np.zeros(s) for s in in_shapes]
        self.outputs = [np.zeros(n) for n in out_sizes]
        self._arg = (_c_real_p * max(n_arg, len(self.inputs)))()
        self._res = (_c_real_p * max(n_res, len(self.outputs)))()
        for i, a in enumerate(self.inputs):
            self._arg[i] = a.ctypes.data_as(_c_real_p)
        for i, a in enumerate(self.outputs):
            self._res[i] = a.ctypes.data_as(_c_real_p)
        self._iw = (ctypes.c_longlong * max(n_iw, 1))()
        self._w = np.zeros(max(n_w, 1))
        self._w_p = self._w.ctypes.data_as(_c_real_p)

    def __call__(self) -> int:
        return int(self._f(self._arg, self._res, self._iw, self._w_p, self._mem))

    def __del__(self) -> None:
        try:
            self._release(self._mem)
            self._decref()
        except Exception:  # interpreter shutdown: the library may already be gone
            pass


# Built problems and loaded libraries, shared by every AccelMpc with the same configuration in a process.
_BUILT: dict[str, tuple[MpcProblem, object, Path | None, str]] = {}


def build_solver(airframe: AirframeConfig, mpc: MpcConfig,
           codegen_dir: str | Path | None) -> tuple[MpcProblem, object, Path | None, str]:
    key = f"{problem_key(airframe, mpc)} codegen={mpc.codegen} dir={codegen_dir and Path(codegen_dir).resolve()}"
    if key in _BUILT:
        return _BUILT[key]
    problem = MpcProblem(airframe, mpc)
    rti = problem.build_rti()
    so_path: Path | None = None
    note = "interpreted: codegen disabled in config"
    if mpc.codegen:
        root = Path(codegen_dir) if codegen_dir is not None else _cache_root()
        candidate = root / f"mavrl_mpc_{problem_key(airframe, mpc)}.so"
        err = cache_problem(root, "the MPC cache folder") or cache_problem(candidate, "the compiled MPC")
        if err is None and not candidate.exists():
            t0 = time.perf_counter()
            try:
                err = _compile(rti, candidate)
            except OSError as exc:
                err = f"cannot write {candidate.parent}: {exc}"
            if err is None:
                log.info("mpc: compiled the RTI step to %s in %.1f s", candidate, time.perf_counter() - t0)
        if err is None:
            so_path, note = candidate, f"compiled: {candidate}"
        else:
            note = f"interpreted: {err}"
            log.warning("mpc: C code generation unavailable (%s); using CasADi's interpreter (slower)", err)
    _BUILT[key] = (problem, rti, so_path, note)
    return _BUILT[key]
