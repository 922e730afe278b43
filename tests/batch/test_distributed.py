"""Several processes, one run (`vaufic_jax.distributed`): the settings, the launcher, and a
killed peer ending the run within the bound (docs/distributed.md). The rows of a 2-process
batch against one process's: tests/batch/test_batch.py (test_two_processes_*)."""

import os
import signal
import subprocess
import sys
import time

import pytest

from vaufic_jax import distributed
from vaufic_jax.distributed import DistributedError, Settings

KILLED_PEER_BOUND_S = 60.0  # issue 31's goal: a killed peer ends the run within 60 s
HEARTBEAT_S = 10  # shorter than the default 30 s, to keep the test short


def test_settings_from_argv_and_env():
    argv = ["--n", "4", "--coordinator", "h:1234", "--num-processes=3", "--process-id", "2"]
    assert distributed.settings_from_argv(argv) == Settings("h:1234", 3, 2)
    env = {"VAUFIC_COORDINATOR": "127.0.0.1:5", "VAUFIC_NUM_PROCESSES": "2",
           "VAUFIC_PROCESS_ID": "1"}  # fmt: skip
    assert distributed.settings_from_env(env) == Settings("127.0.0.1:5", 2, 1)
    assert distributed.settings_from_env({}) is None


@pytest.mark.parametrize(
    "argv",
    [
        ["--coordinator", "h:1"],  # not all three
        ["--coordinator", "h", "--num-processes", "2", "--process-id", "0"],  # no port
        ["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"],  # rank >= N
        ["--coordinator", "h:1", "--num-processes", "two", "--process-id", "0"],
    ],
)
def test_bad_settings_are_named(argv):
    with pytest.raises(DistributedError):
        distributed.settings_from_argv(argv)


def test_launcher_stops_the_others_when_one_fails():
    """Process 1 fails at once; process 0 would sleep 60 s: the launcher stops it and
    returns process 1's exit code, with each process's rank and a share of the cores."""
    code = (
        "import os, sys, time\n"
        "assert os.environ['VAUFIC_NUM_PROCESSES'] == '2' and os.environ['VAUFIC_CPU_DEVICES']\n"
        "sys.exit(3) if os.environ['VAUFIC_PROCESS_ID'] == '1' else time.sleep(60)\n"
    )
    t0 = time.monotonic()
    assert distributed.launch([sys.executable, "-c", code], 2, grace_s=5.0) == 3
    assert time.monotonic() - t0 < 20.0


_PEER = """
import sys, time
from vaufic_jax import distributed
distributed.join_from_argv([])  # the VAUFIC_* variables
print("joined", flush=True)
if distributed.process_index() == 1:
    time.sleep(600)  # killed by the test
distributed.exchange(b"rows", what="rows of its chunk")  # waits for process 1's
"""


@pytest.mark.slow
def test_a_killed_peer_ends_the_run_with_a_clear_error(tmp_path):
    """Two processes join over loopback; process 1 is killed (SIGKILL) while process 0 waits
    for its rows: process 0 ends, failing, within the bound, saying what happened."""
    port = distributed.free_port()
    procs = []
    for i in range(2):
        env = dict(os.environ, VAUFIC_COORDINATOR=f"127.0.0.1:{port}", VAUFIC_NUM_PROCESSES="2",
                   VAUFIC_PROCESS_ID=str(i), VAUFIC_CPU_DEVICES="1",
                   VAUFIC_HEARTBEAT_TIMEOUT_S=str(HEARTBEAT_S))  # fmt: skip
        procs.append(subprocess.Popen([sys.executable, "-c", _PEER], env=env, text=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE))  # fmt: skip
    try:
        assert procs[1].stdout.readline().strip() == "joined"
        procs[1].send_signal(signal.SIGKILL)
        t0 = time.monotonic()
        _, err = procs[0].communicate(timeout=KILLED_PEER_BOUND_S + 30)
        took = time.monotonic() - t0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    print(f"process 0 ended {took:.1f} s after its peer was killed")
    assert procs[0].returncode != 0 and took < min(KILLED_PEER_BOUND_S, 3 * HEARTBEAT_S)
    assert "process 1 is gone" in err or "another task died" in err, err[-2000:]
