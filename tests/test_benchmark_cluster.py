"""
The benchmark on a real Ray cluster: a head and a second node started by ``ray start`` as processes of their own on
this machine, the smoke suite sent to them with ``--ray-address`` and spread over both; then the second node's
raylet killed (SIGKILL) in the middle of a run: the runner submits the lost run again, it goes on from the
checkpoint of its last evaluation on the head, and the grid ends with the table of an undisturbed one to the digit.
The commands are those of the cluster page of the guide, checked word for word.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from sb3_adt.benchmark import cluster
from sb3_adt.benchmark.runner import run_dir

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "guide" / "cluster.rst"
RAY = Path(sys.executable).with_name("ray")

#: The cluster page's commands. The page shows them with port 6379, the client server's 10001 and the folder
#: /tmp/sb3-adt-cluster; the test gives them free ports and folders of its own.
COMMANDS = {
    "token": "ray get-auth-token --generate",
    "head": "ray start --head --port {port} --ray-client-server-port {client_port} --node-ip-address 127.0.0.1 "
    "--num-cpus 1 --include-dashboard false --disable-usage-stats --temp-dir {ray_dir}/head",
    "node": "ray start --address 127.0.0.1:{port} --node-ip-address 127.0.0.1 --num-cpus 1 --disable-usage-stats "
    "--temp-dir {ray_dir}/node",
    "smoke": "python -m sb3_adt.benchmark --suite smoke --ray-address 127.0.0.1:{port} --out {out}/smoke",
    "reference": "python -m sb3_adt.benchmark --suite smoke-long --datasets pendulum --algos vadt dt "
    "--ray-address 127.0.0.1:{port} --out {out}/reference",
    "disturbed": "python -m sb3_adt.benchmark --suite smoke-long --datasets pendulum --algos vadt dt "
    "--ray-address 127.0.0.1:{port} --out {out}/disturbed",
    "restarted": "python -m sb3_adt.benchmark --suite smoke-long --datasets pendulum --algos vadt dt "
    "--ray-address 127.0.0.1:{port} --out {out}/restarted",
    "gpu": "python -m sb3_adt.benchmark --suite smoke --gpus-per-run 1 --ray-address 127.0.0.1:{port} --out {out}/gpu",
}
#: How the page writes them.
ON_THE_PAGE = {"port": 6379, "client_port": 10001, "ray_dir": "/tmp/sb3-adt-cluster/ray", "out": "/tmp/sb3-adt-cluster"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def group_members(pgid: int) -> list[tuple[int, str]]:
    """The live processes (zombies left out) of a process group, with their command lines, read from /proc."""
    members = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            if int(fields[2]) == pgid and fields[0] != "Z":
                members.append((int(entry), Path(f"/proc/{entry}/cmdline").read_text().replace("\0", " ")))
        except (OSError, IndexError, ValueError):
            continue
    return members


class Processes:
    """Every process the test starts, each the leader of a process group of its own (Ray's daemons join it)."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env, self.groups = env, []

    def start(self, command: str, log: Path) -> subprocess.Popen:
        argv = shlex.split(command)
        argv[0] = {"ray": str(RAY), "python": sys.executable}[argv[0]]
        with open(log, "w") as f:  # the child keeps its own copy of the file
            proc = subprocess.Popen(argv, cwd=ROOT, env=self.env, stdout=f, stderr=subprocess.STDOUT,
                                    start_new_session=True)  # fmt: skip
        self.groups.append(proc.pid)
        return proc

    def run(self, command: str, log: Path, timeout: float) -> tuple[int, str]:
        proc = self.start(command, log)
        try:
            proc.wait(timeout=timeout)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
        return proc.wait(), log.read_text()

    def stop_all(self) -> None:
        """SIGKILL every group started, then wait until none of their processes is left."""
        for pgid in self.groups:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pgid, signal.SIGKILL)
        deadline = time.time() + 30
        while any(group_members(pgid) for pgid in self.groups) and time.time() < deadline:
            time.sleep(0.2)


def live_nodes(processes: Processes, address: str, log: Path) -> list[dict]:
    code = (
        "import json, ray\n"
        f"ray.init(address={address!r}, log_to_driver=False)\n"
        "print('NODES', json.dumps([n for n in ray.nodes() if n['Alive']]))\n"
    )
    rc, text = processes.run(f"python -c {shlex.quote(code)}", log, timeout=120)
    assert rc == 0, text[-3000:]
    return json.loads(text.split("NODES ", 1)[1].splitlines()[0])


def wait_for_checkpoint(out: Path, keys: list[tuple[str, str, int]], node_id: str | None, driver: subprocess.Popen):
    """The first run of ``keys`` (on ``node_id``, or anywhere) whose checkpoint is written: key, its step, its pid."""
    deadline = time.time() + 240
    while driver.poll() is None and time.time() < deadline:
        for key in keys:
            attempts = cluster.read_attempts(run_dir(out, *key))
            state = run_dir(out, *key) / "checkpoint" / "state.json"
            if attempts and node_id in (None, attempts[-1].get("node_id")) and state.exists():
                return key, json.loads(state.read_text())["num_timesteps"], attempts[-1]["pid"]
        time.sleep(0.05)
    raise AssertionError(f"no run under {out} wrote a checkpoint (driver exit code {driver.poll()})")


def assert_same_scores(out: Path, reference: Path) -> None:
    """The table and every score of a grid are the reference grid's, to the last digit."""
    assert table_rows(out) == table_rows(reference)
    ours, theirs = (
        {(r["algorithm"], r["dataset"], r["seed"]): {f: r[f] for f in SCORES} for r in json.loads(path.read_text())}
        for path in (out / "results.json", reference / "results.json")
    )
    assert ours == theirs


def table_rows(out: Path) -> list[str]:
    """The score rows of both tables (their footers hold the invocation's time, which differs)."""
    return [line for name in ("table.md", "table_evaluations.md")
            for line in (out / name).read_text().splitlines() if line.startswith("| ")]  # fmt: skip


#: What a result holds that must not change with where and how often it ran.
SCORES = ("steps", "mean_returns", "normalized", "final_returns", "final_return", "final_normalized", "diagnostics")


@pytest.mark.slow
def test_the_grid_spreads_over_two_nodes_and_survives_the_death_of_one(tmp_path):
    ray_dir = Path(tempfile.mkdtemp(prefix="sb3c-", dir="/tmp"))  # Ray's socket paths must stay short
    values = {"port": free_port(), "client_port": free_port(), "ray_dir": ray_dir, "out": tmp_path}
    commands = {name: command.format(**values) for name, command in COMMANDS.items()}
    address = f"127.0.0.1:{values['port']}"
    (tmp_path / "home").mkdir()
    # A home of its own: `ray get-auth-token --generate` writes the cluster's token to ~/.ray/auth_token.
    env = {**os.environ, "HOME": str(tmp_path / "home"), "MINARI_DATASETS_PATH": str(tmp_path / "minari"),
           "RAY_DEDUP_LOGS": "0"}  # fmt: skip
    processes = Processes(env)
    try:
        for name in ("token", "head", "node"):
            rc, text = processes.run(commands[name], tmp_path / f"{name}.log", timeout=180)
            assert rc == 0, f"{name}:\n{text[-3000:]}"
        nodes = live_nodes(processes, address, tmp_path / "nodes.log")
        assert len(nodes) == 2
        second = [n for n in nodes if str(n["RayletSocketName"]).startswith(str(ray_dir / "node"))]
        assert len(second) == 1
        second_id = second[0]["NodeID"]
        (raylet,) = [pid for pid, cmd in group_members(processes.groups[2]) if cmd.split()[0].endswith("/raylet")]

        # The smoke suite: every run on one of the two nodes, both used, each result naming its node.
        rc, text = processes.run(commands["smoke"], tmp_path / "smoke.log", timeout=300)
        assert rc == 0, text[-3000:]
        results = json.loads((tmp_path / "smoke" / "results.json").read_text())
        assert len(results) == 6 and all(r["error"] is None for r in results)
        assert {r["provenance"]["node"]["node_id"] for r in results} == {n["NodeID"] for n in nodes}

        # A run that asks for a GPU on a cluster without one: a clear error before any work.
        rc, text = processes.run(commands["gpu"], tmp_path / "gpu.log", timeout=120)
        assert rc != 0 and "--gpus-per-run 1 asks each run for 1 GPU(s), but no node of the Ray cluster" in text
        assert not (tmp_path / "gpu" / "runs").exists()

        # The same grid twice: undisturbed, then with the second node killed once a run on it has checkpointed.
        rc, text = processes.run(commands["reference"], tmp_path / "reference.log", timeout=300)
        assert rc == 0, text[-3000:]
        out = tmp_path / "disturbed"
        driver = processes.start(commands["disturbed"], tmp_path / "disturbed.log")
        keys = [(algorithm, "pendulum", 0) for algorithm in ("vadt", "dt")]
        key, checkpoint_step, worker = wait_for_checkpoint(out, keys, second_id, driver)
        os.kill(raylet, signal.SIGKILL)
        driver.wait(timeout=300)
        text = (tmp_path / "disturbed.log").read_text()
        assert driver.returncode == 0, text[-3000:]
        assert f"{key[0]} on pendulum seed 0 was lost with its node or worker" in text
        assert "submitted again (1/3)" in text

        # The lost run started again on the head and went on from its checkpoint.
        attempts = cluster.read_attempts(run_dir(out, *key))
        assert [a["node_id"] == second_id for a in attempts] == [True, False]
        result = json.loads((run_dir(out, *key) / "result.json").read_text())
        assert result["error"] is None and result["resumed_at"] == [checkpoint_step] and 0 < checkpoint_step < 1000
        assert result["provenance"]["node"]["node_id"] != second_id
        # The killed node's worker went with its raylet: no second process writes the run's folder.
        assert worker not in {pid for pid, _ in group_members(processes.groups[2])}

        # The table and every score of the disturbed grid are those of the undisturbed one.
        assert_same_scores(out, tmp_path / "reference")

        # A critic's lock left by a run on the dead node is taken over, even from another host; a live node's is not.
        code = (
            "import ray\nfrom pathlib import Path\nfrom sb3_adt.benchmark.critic_cache import _take_lock\n"
            f"ray.init(address={address!r}, log_to_driver=False)\nlock = Path({str(tmp_path / 'critic.lock')!r})\n"
            f"lock.write_text('elsewhere 1 {second_id}')\nassert not _take_lock(lock) and not lock.exists()\n"
            f"lock.write_text('elsewhere 1 {ray_node_id_of_head(nodes, second_id)}')\n"
            "assert not _take_lock(lock) and lock.exists()\nprint('LOCKS TAKEN OVER AS THEY SHOULD')\n"
        )
        rc, text = processes.run(f"python -c {shlex.quote(code)}", tmp_path / "locks.log", timeout=120)
        assert rc == 0 and "LOCKS TAKEN OVER AS THEY SHOULD" in text, text[-3000:]

        # The driver killed in the middle of a run, and the same command again: finished runs are kept, the one
        # started goes on from its checkpoint (Ray ended the dead driver's workers), and the scores are the same.
        out = tmp_path / "restarted"
        driver = processes.start(commands["restarted"], tmp_path / "restarted.log")
        key, checkpoint_step, worker = wait_for_checkpoint(out, keys, None, driver)
        os.killpg(driver.pid, signal.SIGKILL)
        driver.wait()
        deadline = time.time() + 60
        while Path(f"/proc/{worker}").exists() and time.time() < deadline:
            time.sleep(0.2)
        assert not [pid for pid, _ in group_members(processes.groups[1]) if pid == worker]
        rc, text = processes.run(commands["restarted"], tmp_path / "restarted-again.log", timeout=300)
        assert rc == 0, text[-3000:]
        assert json.loads((run_dir(out, *key) / "result.json").read_text())["resumed_at"] == [checkpoint_step]
        assert_same_scores(out, tmp_path / "reference")
    finally:
        processes.stop_all()
        shutil.rmtree(ray_dir, ignore_errors=True)
    left = {pgid: group_members(pgid) for pgid in processes.groups}
    assert not any(left.values()), left


def ray_node_id_of_head(nodes: list[dict], second_id: str) -> str:
    (head,) = [n["NodeID"] for n in nodes if n["NodeID"] != second_id]
    return head


def test_the_cluster_page_shows_the_commands_the_cluster_test_runs():
    text = PAGE.read_text()
    blocks = re.findall(r"\.\. code-block:: bash\n\n((?:   .*\n|\n)+)", text)
    lines = {line.strip() for block in blocks for line in block.splitlines()}
    for name, command in COMMANDS.items():
        assert command.format(**ON_THE_PAGE) in lines, name


def test_a_run_asks_one_cpu_per_thread_and_its_gpus_and_a_cluster_without_them_says_so():
    nodes = [
        {"Alive": True, "Resources": {"CPU": 2.0}},
        {"Alive": True, "Resources": {"CPU": 1.0, "GPU": 1.0}},
        {"Alive": False, "Resources": {"CPU": 64.0, "GPU": 8.0}},  # a dead node places nothing
    ]
    assert cluster.remote_options(1, 0) == {"num_cpus": 1.0, "num_gpus": 0.0, "max_retries": 0,
                                            "retry_exceptions": False}  # fmt: skip
    assert cluster.run_resources(2, 0.5) == {"num_cpus": 2.0, "num_gpus": 0.5}
    cluster.check_resources(nodes, threads=2, gpus_per_run=0)
    cluster.check_resources(nodes, threads=1, gpus_per_run=1)
    with pytest.raises(ValueError, match=r"--gpus-per-run 2 asks each run for 2 GPU\(s\).*ray start \.\.\. --num-gpus"):
        cluster.check_resources(nodes, threads=1, gpus_per_run=2)
    with pytest.raises(ValueError, match=r"reserves 4 CPU\(s\).*--threads 4.*Lower --threads"):
        cluster.check_resources(nodes, threads=4, gpus_per_run=0)
    # A node with the GPU but too few CPUs for the run: the CPUs are named, not the GPU.
    with pytest.raises(ValueError, match=r"reserves 2 CPU\(s\) \(one per torch thread, --threads 2\) and 1 GPU"):
        cluster.check_resources(nodes, threads=2, gpus_per_run=1)
    with pytest.raises(ValueError, match="at least one torch thread"):
        cluster.run_resources(0, 0)


def test_a_run_lost_with_its_node_or_worker_is_told_from_a_failed_one():
    from ray import exceptions

    assert cluster.is_lost(exceptions.WorkerCrashedError())
    assert cluster.is_lost(exceptions.NodeDiedError("node gone"))
    assert cluster.is_lost(exceptions.ObjectLostError("ff" * 28, "", ""))
    # The driver's own objects gone: there is no one left to submit the run again.
    assert not cluster.is_lost(exceptions.OwnerDiedError("ff" * 28, "", ""))
    assert not cluster.is_lost(exceptions.RayTaskError("f", "Traceback", ValueError("a bug")))
    assert not cluster.is_lost(ValueError("a bug"))


def test_without_ray_gpus_per_run_needs_a_cuda_device_here(tmp_path, monkeypatch):
    import torch as th

    from sb3_adt.benchmark.runner import run_benchmark

    if th.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ValueError, match="torch sees no CUDA device on this machine"):
        run_benchmark("smoke", ["iql"], ["stitch"], seeds=1, out=tmp_path / "out", progress=False, gpus_per_run=1)
    assert not (tmp_path / "out" / "runs").exists()
