"""Real Ray clusters for the tests, each in network namespaces of the test's own.

Ray binds the machine's network address even when told 127.0.0.1; in a network namespace that has only
loopback it uses 127.0.0.1. So every Ray process of a test (the nodes and the driver, `pram ... --engine
ray`) runs under `ip netns exec NS`: `RayCluster` starts `ray start --head --block` and one `ray start
--address ... --block` per further node, as a user does on real machines, either all in one namespace
with only loopback, or (veth=True) the head and each worker in a namespace of its own, joined by a veth
pair with addresses the test gives them, so that what crosses between nodes goes through a network
interface. `close` ends the processes it started by their ids, then any process still in its namespaces
(only this cluster's run there), and deletes the namespaces: every process is ended by its own process id, never
by its name. Ports: the head's GCS port is HEAD_PORT (outside 10002-19999, Ray's worker port range); the
others are Ray's choice inside the namespaces.
"""
from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

HEAD_PORT = 6379
READY = "Ray runtime started"
START_ATTEMPTS = 3  # a cluster whose node timed out during startup is started again from scratch
START_TIMEOUT_S = 300.0  # a node comes up in ~7 s on an idle 2-core machine; much later on a busy one
SUBNET = "10.231.{}.{}"  # veth addresses: head .1, workers .2, .3, ... (inside the namespaces only)
TESTS = Path(__file__).resolve().parent


class NodeTimeout(RuntimeError):
    """`ray start` gave up: its raylet did not register in time (Ray's own 30 s)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def netns_unavailable() -> str | None:
    """Why network namespaces cannot be used here (None: they can): not root, no `ip`, not permitted."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) to make a network namespace for the Ray cluster"
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        return "`ip netns add` needs root (Ray clusters of the tests run in a network namespace)"
    name = f"pramprobe{os.getpid()}"
    r = _ip("netns", "add", name, check=False)
    if r.returncode != 0:
        return f"`ip netns add` is not permitted here: {r.stderr.strip() or r.returncode}"
    _ip("netns", "del", name, check=False)
    return None


def ray_unavailable() -> str | None:
    try:
        import ray  # noqa: F401
    except ImportError:
        return 'ray is not installed (pip install "pram[ray]")'
    if shutil.which("ray", path=str(Path(sys.executable).parent)) is None:
        return f"no `ray` command beside {sys.executable}"
    return None


def child_env(**extra: str) -> dict[str, str]:
    """The environment of every process of a test cluster: one thread per process (shared cores, and the
    same arithmetic as the local runs it is compared with), no usage stats, no RAY_ADDRESS of the caller."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", RAY_USAGE_STATS_ENABLED="0", PYTHONUNBUFFERED="1",
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}")
    env.update(extra)
    return env


class Namespace:
    """A network namespace with loopback up; `cmd` prefixes a command to run in it."""

    def __init__(self, name: str):
        self.name = name
        _ip("netns", "add", name)
        self.alive = True
        _ip("netns", "exec", name, "ip", "link", "set", "lo", "up")

    def cmd(self, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.name, *[str(a) for a in argv]]

    def pids(self) -> list[int]:
        r = _ip("netns", "pids", self.name, check=False)
        return [int(p) for p in r.stdout.split()] if r.returncode == 0 else []

    def delete(self) -> None:
        """End what still runs in the namespace (by pid: only this cluster's processes are in it), delete it."""
        if not self.alive:
            return
        for sig, wait_s in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
            pids = self.pids()
            for pid in pids:
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait_s
            while pids and self.pids() and time.monotonic() < deadline:
                time.sleep(0.2)
        _ip("netns", "del", self.name, check=False)
        self.alive = False


@dataclass
class Node:
    ns: Namespace
    ip: str
    proc: subprocess.Popen
    log: list[str] = field(default_factory=list)


def _follow(proc: subprocess.Popen, log: list[str]) -> threading.Event:
    """Collect the process's output lines in log; the event is set on the READY line (or at its end)."""
    ready = threading.Event()

    def read():
        for line in proc.stdout:
            log.append(line.rstrip())
            if READY in line:
                ready.set()
        ready.set()

    threading.Thread(target=read, daemon=True).start()
    return ready


class RayCluster:
    """A head and `nodes - 1` workers (`ray start`), `cpus` CPUs each, in namespaces of their own.

    veth=False: all nodes in one namespace with only loopback (127.0.0.1). veth=True: the head in one
    namespace, each worker in another, joined to the head's by a veth pair (10.231.K.1 / 10.231.K.2);
    the driver always runs in the head's namespace.
    """

    def __init__(self, nodes: int = 2, cpus: int = 1, veth: bool = False, object_store_mb: int = 80):
        self.veth = veth
        self.cpus = cpus
        self.object_store = str(object_store_mb * 1024 * 1024)
        for attempt in range(START_ATTEMPTS):
            self.tag = secrets.token_hex(3)
            self.temp_dir = Path(f"/tmp/prt{self.tag}")  # short: Ray's socket paths must stay < 108 bytes
            # token authentication (Ray's default from 2.61, opt-in since 2.52): a token of this cluster's
            # own, given to every node and driver, as a user gives theirs (README, "Large places on a cluster")
            self.env = child_env(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(self.temp_dir / "auth_token"))
            self.namespaces: list[Namespace] = []
            self.nodes: list[Node] = []
            try:
                self._start(nodes)
                return
            except NodeTimeout:
                self.close()
                if attempt + 1 == START_ATTEMPTS:
                    raise
            except BaseException:
                self.close()
                raise

    # set-up -------------------------------------------------------------------------------------
    def _namespace(self) -> Namespace:
        ns = Namespace(f"pramt{self.tag}{len(self.namespaces)}")
        self.namespaces.append(ns)
        return ns

    def _join(self, head: Namespace, ns: Namespace, k: int) -> tuple[str, str]:
        """A veth pair between head's namespace and ns: (head side address, ns side address)."""
        a, b = f"vp{self.tag}{k}a", f"vp{self.tag}{k}b"
        _ip("link", "add", a, "type", "veth", "peer", "name", b)
        _ip("link", "set", a, "netns", head.name)
        _ip("link", "set", b, "netns", ns.name)
        ha, na = SUBNET.format(k, 1), SUBNET.format(k, 2)
        for where, dev, addr in ((head, a, ha), (ns, b, na)):
            _ip("netns", "exec", where.name, "ip", "addr", "add", f"{addr}/24", "dev", dev)
            _ip("netns", "exec", where.name, "ip", "link", "set", dev, "up")
        return ha, na

    def _ray_start(self, ns: Namespace, ip: str, *args: str) -> Node:
        argv = ["ray", "start", "--block", "--disable-usage-stats", f"--num-cpus={self.cpus}", "--num-gpus=0",
                f"--node-ip-address={ip}", f"--object-store-memory={self.object_store}", *args]
        proc = subprocess.Popen(ns.cmd(argv), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=self.env, start_new_session=True)
        node = Node(ns, ip, proc)
        ready = _follow(proc, node.log)
        self.nodes.append(node)
        if not ready.wait(START_TIMEOUT_S) or proc.poll() is not None:
            # Ray gives a raylet 30 s to register with the GCS; on a machine busy with other work it may not
            log = "\n".join(node.log[-30:])
            error = NodeTimeout if "timed out during startup" in log else RuntimeError
            head = ""
            if node is not self.nodes[0]:
                h = self.nodes[0]
                head = f"\nthe head (exit {h.proc.poll()}):\n" + "\n".join(h.log[-20:])
            raise error(f"ray start {' '.join(args)} did not come up:\n{log}{head}")
        return node

    def _start(self, nodes: int) -> None:
        self.temp_dir.mkdir(mode=0o700)
        (self.temp_dir / "auth_token").write_text(secrets.token_hex(32))
        head_ns = self._namespace()
        head_ip = "127.0.0.1"
        workers: list[tuple[Namespace, str]] = []
        for k in range(1, nodes):
            if self.veth:
                ns = self._namespace()
                ha, na = self._join(head_ns, ns, k)
                head_ip = SUBNET.format(1, 1)  # the head advertises its first veth address
                workers.append((ns, na))
            else:
                workers.append((head_ns, "127.0.0.1"))
        if self.veth and nodes > 2:  # the workers reach each other through the head's namespace
            _ip("netns", "exec", head_ns.name, "sysctl", "-qw", "net.ipv4.ip_forward=1")
            for k, (ns, _) in enumerate(workers, start=1):
                _ip("netns", "exec", ns.name, "ip", "route", "add", "10.231.0.0/16", "via", SUBNET.format(k, 1))
        self.address = f"{head_ip}:{HEAD_PORT}"
        self._ray_start(head_ns, head_ip, "--head", f"--port={HEAD_PORT}", "--include-dashboard=false",
                        f"--temp-dir={self.temp_dir}")
        for ns, ip in workers:
            self._ray_start(ns, ip, f"--address={self.address}")

    # use ----------------------------------------------------------------------------------------
    @property
    def head(self) -> Node:
        return self.nodes[0]

    def cmd(self, argv: list[str]) -> list[str]:
        """argv to run in the head's namespace (a driver: pram ... --engine ray --ray-address ADDRESS)."""
        return self.head.ns.cmd(argv)

    def run(self, argv: list[str], timeout: float = 900, **kw) -> subprocess.CompletedProcess:
        return subprocess.run(self.cmd(argv), capture_output=True, text=True, env=self.env, timeout=timeout, **kw)

    def popen(self, argv: list[str], **kw) -> subprocess.Popen:
        return subprocess.Popen(self.cmd(argv), env=self.env, **kw)

    def pram(self, *args, timeout: float = 900) -> subprocess.CompletedProcess:
        """`pram ARGS --engine ray --ray-address ADDRESS` as a driver in the head's namespace."""
        return self.run([sys.executable, "-m", "pram", *map(str, args), "--engine", "ray",
                         "--ray-address", self.address], timeout=timeout)

    def probe(self, *args: str, timeout: float = 300) -> dict:
        """tests/ray_probe.py ADDRESS ARGS in the head's namespace: its JSON answer."""
        r = self.run([sys.executable, str(TESTS / "ray_probe.py"), self.address, *args], timeout=timeout)
        if r.returncode != 0:
            raise RuntimeError(f"ray_probe {' '.join(args)} failed ({r.returncode}):\n{r.stderr[-3000:]}")
        return json.loads(r.stdout.strip().splitlines()[-1])

    def close(self) -> None:
        """The `ray start` processes by their ids (worker nodes first), then whatever is left in the
        namespaces (by pid), the namespaces, the cluster's temp dir."""
        for node in reversed(self.nodes):
            if node.proc.poll() is None:
                node.proc.terminate()
        for node in reversed(self.nodes):
            try:
                node.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                node.proc.kill()
                node.proc.wait(timeout=10)
        for ns in reversed(self.namespaces):
            ns.delete()
        shutil.rmtree(self.temp_dir, ignore_errors=True)

    def __enter__(self) -> "RayCluster":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
