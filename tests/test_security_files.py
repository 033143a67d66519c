"""Files whose contents steer the drone are checked before use: the compiled MPC library (loaded with ctypes) only
from a cache folder and a file that this user or root owns and nobody else can write; the MAVLink signing key
owned by this user or root, and not a guessable placeholder (all zero, one repeated byte, a short pattern)."""

from __future__ import annotations

import os
import shutil

import pytest

from mavrl_deploy.config import load_sim_config
from mavrl_deploy.mavlink.signing import SigningKeyError, load_signing_key
from mavrl_deploy.mpc.codegen import cache_problem
from mavrl_deploy.mpc.controller import AccelMpc

as_root = pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="chown to another user needs root")


@pytest.fixture(scope="module")
def sim():
    return load_sim_config()


@pytest.fixture(scope="module")
def built_cache(tmp_path_factory, sim):
    """A private cache folder with the compiled MPC in it (compiled once for the module)."""
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("no C compiler: the MPC runs interpreted and loads no library")
    folder = tmp_path_factory.mktemp("mpc-cache")
    os.chmod(folder, 0o700)
    mpc = AccelMpc(sim.airframe, sim.mpc, codegen_dir=folder)
    assert mpc.backend == "compiled", mpc.backend_note
    return folder


def _copy_cache(src, dst, mode: int = 0o700):
    shutil.copytree(src, dst)
    os.chmod(dst, mode)
    return dst


@pytest.mark.parametrize("mode", [0o770, 0o777, 0o1777])
def test_cache_folder_others_can_write_is_not_loaded(built_cache, tmp_path, sim, mode):
    folder = _copy_cache(built_cache, tmp_path / "cache", mode)
    mpc = AccelMpc(sim.airframe, sim.mpc, codegen_dir=folder)
    assert mpc.backend == "interpreted"
    assert f"the MPC cache folder {folder} is writable by other users" in mpc.backend_note, mpc.backend_note


def test_library_others_can_write_is_not_loaded(built_cache, tmp_path, sim):
    folder = _copy_cache(built_cache, tmp_path / "cache")
    (lib,) = folder.glob("mavrl_mpc_*.so")
    os.chmod(lib, 0o666)
    mpc = AccelMpc(sim.airframe, sim.mpc, codegen_dir=folder)
    assert mpc.backend == "interpreted" and f"the compiled MPC {lib} is writable by other users" in mpc.backend_note


@as_root
def test_library_owned_by_another_user_is_not_loaded(built_cache, tmp_path, sim):
    folder = _copy_cache(built_cache, tmp_path / "cache")
    (lib,) = folder.glob("mavrl_mpc_*.so")
    os.chown(lib, 54321, -1)
    mpc = AccelMpc(sim.airframe, sim.mpc, codegen_dir=folder)
    assert mpc.backend == "interpreted" and "is owned by uid 54321" in mpc.backend_note, mpc.backend_note
    os.chown(lib, 0, -1)
    os.chown(folder, 54321, -1)
    assert "the MPC cache folder" in cache_problem(folder, "the MPC cache folder")


def test_private_cache_loads_and_a_new_one_is_created_private(built_cache, tmp_path, sim):
    assert AccelMpc(sim.airframe, sim.mpc, codegen_dir=_copy_cache(built_cache, tmp_path / "c")).backend == "compiled"
    assert cache_problem(tmp_path / "absent", "x") is None
    fresh = tmp_path / "fresh" / "mpc"
    from mavrl_deploy.mpc import codegen as mpc_module

    problem = mpc_module.MpcProblem(sim.airframe, sim.mpc)
    assert mpc_module._compile(problem.build_rti(), fresh / "lib.so") is None
    assert (os.stat(fresh).st_mode & 0o077) == 0


def _key(tmp_path, data: bytes, name: str = "key.bin"):
    p = tmp_path / name
    p.write_bytes(data)
    os.chmod(p, 0o600)
    return p


@pytest.mark.parametrize("data, needle", [
    (bytes(32), "all zero"),
    (b"\xff" * 32, "only 1 distinct byte value"),
    (b"abcd" * 8, "only 4 distinct byte value"),
    ((bytes(32)).hex().encode() + b"\n", "all zero"),
])
def test_guessable_signing_key_is_refused(tmp_path, data, needle):
    with pytest.raises(SigningKeyError) as info:
        load_signing_key(_key(tmp_path, data))
    assert needle in str(info.value) and "head -c 32 /dev/urandom" in str(info.value)


def test_random_signing_key_loads(tmp_path):
    key = os.urandom(32)
    while len(set(key)) < 8:       # astronomically unlikely; keeps the test exact
        key = os.urandom(32)
    assert load_signing_key(_key(tmp_path, key)) == key


@as_root
def test_signing_key_owned_by_another_user_is_refused(tmp_path):
    p = _key(tmp_path, bytes(range(32)))
    os.chown(p, 54321, -1)
    with pytest.raises(SigningKeyError, match="owned by uid 54321"):
        load_signing_key(p)
