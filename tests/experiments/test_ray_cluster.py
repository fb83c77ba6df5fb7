"""A real Ray cluster on this machine, as docs/sweeps.md sets one up: a head (at this machine's IP) and a second node
(at 127.0.0.2), started with ``ray start``, one CPU each, Ray 2.60's token authentication on (a token of the test's
own), free ports and a temp folder of their own; ``compare --seeds`` on it with ``--address``; the second node killed
in the middle of a sweep; NLDMPF on two Ray actors, one per node (``compare --nldmpf-actors 2 --address``),
bit-identical to one process; the one-line errors of an address Ray cannot use. Every process the test starts is
stopped at the end by its process group or by a mark in its environment (never ``ray stop``, which stops every Ray on
the machine).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")
from ray._private.utils import get_ray_client_dependency_error  # noqa: E402

RAY = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
pytestmark = [pytest.mark.skipif(RAY is None, reason="the ray command line is not installed"),
              pytest.mark.skipif(sys.platform != "linux", reason="127.0.0.2 and /proc: Linux")]

NODE_IP = "127.0.0.2"
"""The second node's address: another than the head's (Ray gives the head this machine's IP), as on two machines."""
SWEEP = ["-m", "experiments.compare", "--policies", "olfati-saber", "--scenario", "free_flocking", "--seeds", "6",
         "--duration", "12", "--no-progress"]
"""A short sweep: 6 runs of about half a second each (12 s of Olfati-Saber at dt = 0.02 s)."""
TIMEOUT_S = 120
ROOT = Path(__file__).resolve().parents[2]
"""The repository: the Ray workers import flockenv and experiments from it, as the driver does."""


def _free_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports free on this machine just now."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _stop_group(pgid: int) -> None:
    """SIGKILL the process group ``pgid`` (one ``ray start`` and all it started) and wait until it is gone."""
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        return
    deadline = time.time() + 5.0
    while time.time() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)


def _kill(pids: list[int]) -> None:
    for pid in pids:
        if pid != os.getpid():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _holding(marker: bytes) -> list[int]:
    """The processes whose environment holds ``marker`` (a Ray worker renames itself and leaves its group)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and marker in (proc / "environ").read_bytes().split(b"\0"):
                pids.append(int(proc.name))
        except OSError:  # gone, or not ours to read
            pass
    return pids


class Cluster:
    """A head and one more node, each a ``ray start`` in a process group of its own (:meth:`kill_node`,
    :meth:`stop`); ``env`` holds the token, as a driver of this cluster needs it."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.token = secrets.token_hex(32)
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
        self.env.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=self.token, RAY_USAGE_STATS_ENABLED="0",
                        PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
        self.groups: dict[str, int] = {}
        self.port = _free_ports(1)[0]
        self.address = f"127.0.0.1:{self.port}"

    def start(self) -> None:
        names = ("node-manager", "object-manager", "dashboard", "dashboard-agent-listen", "dashboard-agent-grpc",
                 "runtime-env-agent", "metrics-export")
        if get_ray_client_dependency_error() is None:  # a Ray Client server starts (only) with ray[client]
            names += ("ray-client-server",)
        head_ports = dict(zip(names, _free_ports(len(names)), strict=True))
        self._ray_start("head", ["--head", "--port", str(self.port), "--include-dashboard", "false"], head_ports)
        node_ports = dict(zip(("node-manager", "object-manager", "dashboard-agent-listen", "dashboard-agent-grpc",
                               "runtime-env-agent", "metrics-export"), _free_ports(6), strict=True))
        self._ray_start("node", ["--address", self.address, "--node-ip-address", NODE_IP], node_ports)

    def _ray_start(self, name: str, args: list[str], ports: dict[str, int]) -> None:
        temp = self.root / name
        temp.mkdir()
        argv = [RAY, "start", *args, "--num-cpus", "1", "--object-store-memory", str(100 * 2**20),
                "--disable-usage-stats", "--temp-dir", str(temp),
                *[x for key, port in ports.items() for x in (f"--{key}-port", str(port))]]
        env = {**self.env, "FLOCKENV_TEST_RAY_NODE": self._marker(name)}  # every process of the node inherits it
        with open(self.root / f"{name}.log", "w") as log:
            proc = subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.groups[name] = proc.pid  # its own session: the group of every process it starts
        if proc.wait(timeout=TIMEOUT_S) != 0:
            raise RuntimeError(f"ray start ({name}) failed:\n{(self.root / f'{name}.log').read_text()[-3000:]}")

    def _marker(self, name: str) -> str:
        return f"{self.root}/{name}"

    def kill_node(self) -> None:
        """The second node's every process killed at once, as a machine lost: its ``ray start``'s process group,
        and its Ray workers (each in a process group of its own) by the node's mark in their environment."""
        os.killpg(self.groups.pop("node"), signal.SIGKILL)
        _kill(_holding(f"FLOCKENV_TEST_RAY_NODE={self._marker('node')}".encode()))

    def stop(self) -> None:
        """Every process of the cluster stopped: each ``ray start``'s group, then any process left with its token."""
        for pgid in self.groups.values():
            _stop_group(pgid)
        _kill(_holding(f"RAY_AUTH_TOKEN={self.token}".encode()))


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The sweep in one process (``--workers 1``), started before the cluster, beside its start; its folder."""
    out = tmp_path_factory.mktemp("local") / "out"
    proc = _sweep(out, {k: v for k, v in os.environ.items() if not k.startswith("RAY_")})
    try:
        yield proc, out
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def cluster():
    # Ray's unix sockets live under the temp folder (at most 107 characters), so a short one of its own in /tmp
    root = Path(tempfile.mkdtemp(prefix="rc", dir="/tmp"))
    c = Cluster(root)
    try:
        c.start()
        yield c
    finally:
        c.stop()
        shutil.rmtree(root, ignore_errors=True)


def _runs(out: Path) -> dict[str, dict]:
    """The run files of a ``compare --seeds`` sweep in ``out``, by name."""
    return {p.name: json.loads(p.read_text()) for p in sorted((out / "seeds").glob("*.json"))}


def _results(out: Path) -> tuple[list[dict], dict[str, dict]]:
    """The sweep's summary and its runs' results, wall times left out (the only numbers that may differ)."""
    table = [r for r in json.loads((out / "montecarlo.json").read_text()) if r["metric"] != "wall_time_s"]
    runs = {name: {k: v for k, v in run["result"].items() if k != "wall_time_s"} for name, run in _runs(out).items()}
    return table, runs


def _sweep(out: Path, env: dict[str, str], *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *SWEEP, "--out", str(out), *extra], env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen) -> str:
    """``proc``'s stderr once it ended with status 0."""
    _, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 0, err[-3000:]
    return err


def test_nldmpf_on_two_actors_one_per_node_is_one_process_run_bit_for_bit(cluster, tmp_path):
    """``compare --nldmpf-actors 2 --address``: NLDMPF's agents split over two Ray actors, one on each node (before
    the test below kills the second node); the trajectory and counters of NLDMPF in this process, bit for bit."""
    import numpy as np

    from experiments import compare
    from policies.rollout import run_episode

    out = tmp_path / "out"
    argv = ["-m", "experiments.compare", "--policies", "nldmpf", "--qp-solver", "batched", "--nldmpf-actors", "2",
            "--address", cluster.address, "--duration", "6", "--no-progress", "--out", str(out)]
    done = subprocess.run([sys.executable, *argv], env=cluster.env, cwd=ROOT, capture_output=True, text=True,
                          timeout=TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "nldmpf: on 2 Ray actors on 2 node(s)" in done.stdout
    stats = json.loads((out / "diagnostics.json").read_text())["nldmpf"]["policy_stats"]
    assert len(set(stats["actor_nodes"])) == 2 and stats["actors"] == 2 and stats["steps"] == 20
    policy = compare.make_policy("nldmpf", "obstacles", {"qp_solver": "batched"})
    record = run_episode(compare.make_env(policy, "obstacles", "paper", 6.0, 5.0), policy, seed=0, progress=False)
    remote = np.load(out / "trajectory_nldmpf.npz")
    np.testing.assert_array_equal(remote["states"], record.states[:-1])
    np.testing.assert_array_equal(remote["final_state"], record.states[-1])
    np.testing.assert_array_equal(remote["actions"], record.actions)
    one = record.policy_stats
    assert {k: stats[k] for k in ("agent_steps", "sqp_iterations", "qp_failures", "fallbacks", "converged")} == {
        k: one[k] for k in ("agent_steps", "sqp_iterations", "qp_failures", "fallbacks", "converged")}


def test_a_sweep_on_a_two_node_cluster_gives_the_local_results_and_survives_a_lost_node(local_sweep, cluster,
                                                                                          tmp_path):
    joined = _finish(_sweep(tmp_path / "cluster", cluster.env, "--address", cluster.address))
    assert f"the Ray cluster at {cluster.address} accepts this process" in joined
    assert "2 node(s), 2 CPU(s)" in joined
    local, local_out = local_sweep
    _finish(local)
    assert _results(tmp_path / "cluster") == _results(local_out)
    where = [run["ran_on"] for run in _runs(tmp_path / "cluster").values()]
    assert len({w["node_id"] for w in where}) == 2 and NODE_IP in {w["node_ip"] for w in where}  # both ran some
    assert all(w["hostname"] == socket.gethostname() and w["pid"] > 0 for w in where)

    cut = tmp_path / "cut"  # the second node lost in the middle of a sweep: Ray runs its run again on the head
    driver = _sweep(cut, cluster.env, "--address", cluster.address)
    deadline = time.time() + TIMEOUT_S
    while (time.time() < deadline and driver.poll() is None
           and not any(run["ran_on"]["node_ip"] == NODE_IP for run in _runs(cut).values())):
        time.sleep(0.05)
    before = _runs(cut)
    assert driver.poll() is None and 0 < len(before) < 6, "the sweep ended before the node could be killed"
    cluster.kill_node()
    _finish(driver)
    assert _results(cut) == _results(local_out)
    after = _runs(cut)
    assert all(after[name] == run for name, run in before.items())  # the runs that were done are kept as they were
    assert any(run["ran_on"]["node_ip"] != NODE_IP for name, run in after.items() if name not in before)


def _no_token(env: dict[str, str]) -> dict[str, str]:
    return {k: v for k, v in env.items() if not k.startswith("RAY_AUTH_")}


@pytest.mark.parametrize("problem", ["no token", "another token"])
def test_a_cluster_that_refuses_the_token_ends_the_script_with_one_line_before_its_folder(cluster, tmp_path, problem):
    env = _no_token(cluster.env) if problem == "no token" else {**cluster.env, "RAY_AUTH_TOKEN": "0" * 64}
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, *SWEEP, "--address", cluster.address, "--out", str(tmp_path / "out")],
                          env=env, cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT_S)
    seconds = time.perf_counter() - t0
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert lines == [f"checking the Ray cluster at {cluster.address} ...", lines[-1]], done.stderr  # and one error
    assert lines[-1].startswith(f"compare.py: error: --address: the Ray cluster at {cluster.address} refused this "
                                "process: ")
    assert ("sends no token (RAY_AUTH_MODE=unset); export RAY_AUTH_MODE=token" if problem == "no token" else
            "its token is not the one this process sends (from RAY_AUTH_TOKEN)") in lines[-1]
    assert "`ray get-auth-token` on the head" in lines[-1]
    assert not (tmp_path / "out").exists()  # refused before the output folder was claimed
    assert seconds < 15  # not Ray's 20 s of retries (a script's imports and one probe)


def test_a_firewall_that_drops_the_packets_is_named(monkeypatch):
    from experiments import sweep

    def dropped(address, timeout):
        raise TimeoutError("timed out")

    monkeypatch.setattr(sweep.socket, "create_connection", dropped)
    with pytest.raises(sweep.RayAddressError, match=r"^cannot reach the Ray cluster at 10.0.0.5:6379: no answer "
                                                    r"within 5 s \(a firewall dropping port 6379, a wrong IP, or"):
        sweep.check_address("10.0.0.5:6379", quiet=True)


def test_an_address_with_nothing_there_is_one_line_naming_the_cause(tmp_path, capsys):
    from experiments import compare
    from experiments.sweep import RayAddressError, _version_mismatch, check_address

    port = _free_ports(1)[0]
    t0 = time.perf_counter()
    with pytest.raises(SystemExit) as exit_:
        compare.main([*SWEEP[2:], "--address", f"127.0.0.1:{port}", "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2 and time.perf_counter() - t0 < 10  # (with the import of compare)
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.endswith(f"error: --address: cannot reach the Ray cluster at 127.0.0.1:{port}: nothing listens on "
                        f"port {port} there (no head started with `ray start --head --port {port}`, another port, or "
                        "a firewall rejecting it)")
    assert not (tmp_path / "out").exists()
    for address, message in (("10.0.0.5", "is not HOST:PORT"), ("no-such-host.invalid:6379", "does not resolve")):
        with pytest.raises(RayAddressError, match=message):
            check_address(address, quiet=True)
    with socket.socket() as silent:  # a port that takes the connection and never answers: Ray's client waits 40 s
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        address = f"127.0.0.1:{silent.getsockname()[1]}"
        t0 = time.perf_counter()
        with pytest.raises(RayAddressError, match=f"^{address} accepts connections but gave no answer as a Ray head "
                                                  "within 1 s"):
            check_address(address, timeout_s=1.0, quiet=True)
        assert time.perf_counter() - t0 < 10
    assert _version_mismatch(("2.60.0", "3.11.7"), ("2.60.0", "3.11.7")) is None
    assert _version_mismatch(("2.59.0", "3.11.7"), ("2.60.0", "3.11.9")) == (
        "runs Ray 2.59.0 on Python 3.11.7, this machine Ray 2.60.0 on Python 3.11.9: every node and the driver need "
        "the same Ray and Python versions")
