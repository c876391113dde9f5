"""``safetaxi campaign --ray ADDRESS``: a local Ray head on loopback with two workers runs the
same cases as the local process pool and gives the same report (timings aside), whether it is
named by its GCS address, found with ``auto`` or reached through Ray Client (``ray://``)."""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest

from safetaxi.paths import program_env

pytest.importorskip("ray", reason="the [cluster] extra (scripts/test.sh installs it)")

TIMINGS = {"wall_s", "wall_s_mean", "throughput_cases_per_min", "solver_p99_ms", "plots"}


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class Head:
    gcs: str  # HOST:PORT
    client: str  # ray://HOST:PORT
    temp_dir: Path

    def client_server_logs(self) -> str:
        """The Ray Client servers' logs (why a ``ray://`` connection failed)."""
        return "\n".join(f"{f.name}: {f.read_text(errors='replace')[-6000:]}"
                         for f in sorted(self.temp_dir.glob("session_latest/logs/ray_client_server*")))

    def fail_next_client_server(self) -> None:
        """The next server the head starts for a Ray Client connection exits at once."""
        (self.temp_dir / FAIL_NEXT).touch()


FAIL_NEXT = "fail-next-client-server"
# on the head's PYTHONPATH: a per-connection Ray Client server ("specific-server") exits before it
# serves when the test has armed it (the file exists; taking the file disarms it)
SITECUSTOMIZE = f"""
import os
if b"specific-server" in open("/proc/self/cmdline", "rb").read():
    try:
        os.unlink(os.path.join(os.environ["SAFETAXI_TEST_RAY_DIR"], {FAIL_NEXT!r}))
    except FileNotFoundError:
        pass
    else:
        os._exit(1)
"""


@pytest.fixture(scope="module")
def ray_head():
    ray = str(Path(sys.executable).with_name("ray"))
    tmp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))  # short: Ray's socket paths must fit in 107 bytes
    (tmp / "site").mkdir()
    (tmp / "site" / "sitecustomize.py").write_text(SITECUSTOMIZE)
    env = program_env()
    env.update(PYTHONPATH=f"{tmp / 'site'}{os.pathsep}{env['PYTHONPATH']}", SAFETAXI_TEST_RAY_DIR=str(tmp))
    port, client_port = _free_tcp_port(), _free_tcp_port()
    start = subprocess.run(
        [ray, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
         f"--ray-client-server-port={client_port}", "--include-dashboard=false", "--disable-usage-stats",
         f"--temp-dir={tmp}", "--object-store-memory=100000000"],
        env=env, capture_output=True, text=True, timeout=180)
    assert start.returncode == 0, start.stdout + start.stderr
    try:
        yield Head(f"127.0.0.1:{port}", f"ray://127.0.0.1:{client_port}", tmp)
    finally:
        subprocess.run([ray, "stop", "--force"], env=program_env(), capture_output=True, timeout=120)
        shutil.rmtree(tmp, ignore_errors=True)


def _without_timings(x):
    if isinstance(x, dict):
        return {k: _without_timings(v) for k, v in x.items() if k not in TIMINGS}
    if isinstance(x, list):
        return [_without_timings(v) for v in x]
    return x


def _campaign(out: Path, *args: str, families: str = "single,walkers", n: int = 2,
              env: dict[str, str] | None = None, head: Head | None = None) -> dict:
    r = subprocess.run([sys.executable, "-m", "safetaxi.cli", "campaign", "--out", str(out), "--families",
                        families, "--n", str(n), *args], env={**program_env(), **(env or {})},
                       capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 1), r.stderr + (head.client_server_logs() if head else "")  # 1: a target failed on so few cases; the report says which
    return json.loads((out / "report.json").read_text())


def test_a_campaign_on_ray_gives_the_local_pools_report(ray_head, tmp_path):
    on_ray = _campaign(tmp_path / "ray", "--ray", ray_head.gcs)
    local = _campaign(tmp_path / "local", "--workers", "2")
    assert on_ray["cases"] == local["cases"] == 8
    assert _without_timings(on_ray) == _without_timings(local)
    rows = {(r["family"], r["seed"], r["method"]): r for r in
            map(json.loads, (tmp_path / "ray" / "results.jsonl").read_text().splitlines())}
    assert all(r["outcome"] != "error" for r in rows.values()), [r.get("error") for r in rows.values()]


def test_a_hil_campaign_on_ray_gives_the_local_pools_report(ray_head, tmp_path):
    """Each case on a Ray worker runs the companions through the lockstep harness, isolated (its
    own ports, scratch directory, processes), and compares them with ``simulate``."""
    args = ("--through", "hil", "--methods", "safetaxi")
    on_ray = _campaign(tmp_path / "ray", *args, "--ray", ray_head.gcs, families="single")
    local = _campaign(tmp_path / "local", *args, "--workers", "1", families="single")
    assert on_ray["cases"] == local["cases"] == 2
    assert _without_timings(on_ray) == _without_timings(local)
    rows = [json.loads(line) for line in (tmp_path / "ray" / "results.jsonl").read_text().splitlines()]
    assert {r["through"] for r in rows} == {"hil"} and all(r["outcome"] != "error" for r in rows), rows
    assert not any(r.get("diverged") for r in rows), rows


@pytest.mark.parametrize("how", ["auto", "client"])
def test_a_cluster_found_with_auto_or_reached_by_ray_client_runs_the_same_cases(ray_head, tmp_path, how):
    """``auto`` finds the cluster RAY_ADDRESS names (as on a cluster's own node); ``ray://`` goes
    through the head's Ray Client server, as from outside a KubeRay cluster."""
    address, env = ("auto", {"RAY_ADDRESS": ray_head.gcs}) if how == "auto" else (ray_head.client, None)
    on_ray = _campaign(tmp_path / "ray", "--ray", address, families="single", n=1, env=env, head=ray_head)
    local = _campaign(tmp_path / "local", "--workers", "1", families="single", n=1)
    assert on_ray["cases"] == local["cases"] == 2
    assert _without_timings(on_ray) == _without_timings(local)


def test_a_ray_client_connection_the_head_fails_is_tried_again(ray_head, tmp_path):
    """The head's server for the first connection dies before it serves (as one did in CI, with
    no log): the campaign connects again and runs the cases."""
    ray_head.fail_next_client_server()
    out = tmp_path / "ray"
    r = subprocess.run([sys.executable, "-m", "safetaxi.cli", "campaign", "--out", str(out), "--families", "single",
                        "--n", "1", "--ray", ray_head.client], env=program_env(), capture_output=True, text=True,
                       timeout=600)
    assert not (ray_head.temp_dir / FAIL_NEXT).exists(), "the head started no server to fail"
    assert r.returncode in (0, 1), r.stderr + ray_head.client_server_logs()
    assert "failed connection 1 of 3" in r.stderr and "Traceback" not in r.stderr, r.stderr
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(row["outcome"] != "error" for row in rows), rows


def test_an_unreachable_ray_address_is_a_clear_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "safetaxi.cli", "campaign", "--out", str(tmp_path / "c"), "--n", "1",
                        "--ray", f"127.0.0.1:{_free_tcp_port()}"], env=program_env(), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2 and "no Ray cluster there" in r.stderr and "Traceback" not in r.stderr
