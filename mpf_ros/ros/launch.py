"""Starting and stopping the localizer from a tool (demo, bench-node), and the tool's own
background-spun node: the pieces both tools need, in one place."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path


def localizer_command() -> list[str]:
    """The installed ``lib/mpf_ros/localizer`` of this prefix, else the module."""
    exe = Path(sys.prefix) / 'lib' / 'mpf_ros' / 'localizer'
    return [str(exe)] if exe.is_file() else [sys.executable, '-m', 'mpf_ros.ros.localizer_node']


def _pdeathsig_setter():
    """Linux: a function for the child (between fork and exec) that asks the kernel to SIGTERM
    it when its parent dies. Resolved here, in the parent, so the child only makes the call."""
    try:
        import ctypes
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, 15)  # PR_SET_PDEATHSIG, SIGTERM


def start_localizer(params: dict, **popen_kwargs) -> subprocess.Popen:
    """Start the installed localizer node with ``params`` in its own process, tied to this
    one: it is terminated when this process exits (also on SIGTERM, e.g. from ``timeout``),
    never left running as an orphan."""
    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        # let SIGTERM unwind through the callers' finally blocks, which stop the node
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    cmd = localizer_command() + ['--ros-args'] + \
        [x for k, v in params.items() for x in ('-p', f'{k}:={v}')]
    kwargs = {'env': dict(os.environ)}
    setter = _pdeathsig_setter() if sys.platform.startswith('linux') else None
    if setter is not None:
        kwargs['preexec_fn'] = setter
    kwargs.update(popen_kwargs)
    return subprocess.Popen(cmd, **kwargs)


def stop_localizer(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGTERM, then SIGKILL if the node has not exited within ``timeout`` seconds."""
    proc.terminate()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def spinning_node(name: str):
    """``rclpy.init`` and a node spun by a background executor thread; on exit the thread is
    joined before rclpy shuts down (a spinning thread left at exit aborts the interpreter)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    rclpy.init()
    node = rclpy.create_node(name)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        yield node
    finally:
        executor.shutdown()
        spinner.join(5.0)
        node.destroy_node()
        rclpy.try_shutdown()


def shipped_dds_profile() -> Path:
    """``config/fastdds_localhost.xml`` as installed (share/mpf_ros/config) or in a checkout."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory('mpf_ros')))
    except (ImportError, LookupError, ValueError, OSError):  # no ament index in the env
        pass
    candidates += [Path(sys.prefix) / 'share' / 'mpf_ros', Path(__file__).resolve().parents[2]]
    for base in candidates:
        if (base / 'config' / 'fastdds_localhost.xml').is_file():
            return base / 'config' / 'fastdds_localhost.xml'
    return candidates[-1] / 'config' / 'fastdds_localhost.xml'
