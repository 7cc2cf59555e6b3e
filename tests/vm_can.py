"""Run the SocketCAN tests in one virtual machine that has a vcan0 bus.

    python -m tests.vm_can --pytest-args "-m 'vcan or vivid' tests"

boots the host's stock kernel with virtme-ng (``vng``, qemu without KVM), loads
``vcan``, creates and raises ``vcan0``, loads ``vivid`` (two V4L2 capture devices for
the camera tests), runs pytest in the guest with this
virtualenv's python on the repository (which the guest sees read-only), and
exits with the guest's pytest exit code ("no tests collected" is a failure).
Imports are very slow in the guest, so pytest first collects on the host and
the guest imports only the test modules that hold selected tests
(``--all-files`` turns that off).
Results (pytest log, junit XML, exit code) go to ``--out`` (a new temporary
directory by default), the only directory the guest can write. The guest has
no network. Needs: qemu-system-x86_64, a /boot/vmlinuz-*-amd64 kernel with its
modules, busybox (static) and the ``virtme-ng`` package (scripts/setup installs
them all).
"""

from __future__ import annotations

import argparse
import glob
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
GUEST_UP = "vm_can: guest up"
# the kernel's V4L2 test driver, beside vcan in the same boot: two instances with one capture node each
VIVID = "modprobe vivid n_devs=2 node_types=0x1,0x1"
DEFAULT_MARKS = "vcan or vivid"
NO_TESTS = 5  # pytest's exit code when nothing was collected
FILES_ENV = "HANDLE_VM_CAN_FILES"


def log(msg: str) -> None:
    print(f"vm_can: {msg}", flush=True)


def find_kernel(explicit: str | None) -> Path | None:
    if explicit:
        return Path(explicit)
    def version(path: str) -> list[tuple[int, int | str]]:
        return [(0, int(x)) if x.isdigit() else (1, x) for x in path.replace("-", ".").split(".")]

    kernels = sorted(glob.glob("/boot/vmlinuz-*"), key=version)
    return Path(kernels[-1]) if kernels else None


def missing_requirements(kernel: Path | None) -> list[str]:
    """Why the VM cannot start here (empty when it can)."""
    missing = []
    if not (VENV_BIN / "vng").exists() and not shutil.which("vng"):
        missing.append("virtme-ng is not installed (pip install virtme-ng; it is in the test extras)")
    if not shutil.which("qemu-system-x86_64"):
        missing.append("qemu-system-x86_64 not found (apt-get install qemu-system-x86)")
    if not (Path("/bin/busybox").exists() or shutil.which("busybox")):
        missing.append("busybox not found (apt-get install busybox-static)")
    if kernel is None or not kernel.exists():
        missing.append(f"no kernel {'at ' + str(kernel) if kernel else 'in /boot'} (apt-get install linux-image-amd64)")
    elif not os.access(kernel, os.R_OK):
        missing.append(f"kernel {kernel} is not readable (run as root or chmod it)")
    else:
        release = kernel.name.removeprefix("vmlinuz-")
        if not glob.glob(f"/lib/modules/{release}/kernel/drivers/net/can/vcan.ko*"):
            missing.append(f"no vcan module for kernel {release} in /lib/modules/{release}")
    return missing


def pytest_ignore_collect(collection_path: Path, config) -> bool | None:
    """pytest hook (``-p tests.vm_can`` in the guest): skip importing test modules
    that the host found to hold no selected test; imports are what is slow there."""
    allowed = os.environ.get(FILES_ENV)
    if not allowed or collection_path.suffix != ".py" or collection_path.name == "conftest.py":
        return None
    return True if str(collection_path.resolve()) not in allowed.split(os.pathsep) else None


def selected_test_files(pytest_args: list[str]) -> list[str] | None:
    """Test files holding the tests ``pytest_args`` select, collected on the (fast) host;
    None when that does not work (the guest then collects everything itself)."""
    cmd = [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", *pytest_args]
    try:
        done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    except (OSError, subprocess.TimeoutExpired) as exc:
        log(f"host collection failed ({exc}); the guest collects all tests")
        return None
    files = sorted({str((REPO / line.split("::", 1)[0]).resolve()) for line in done.stdout.splitlines() if "::" in line})
    if done.returncode != 0 or not files:
        log(f"host collection gave exit code {done.returncode}; the guest collects all tests")
        return None
    log(f"selected tests are in {len(files)} file(s): {', '.join(Path(f).name for f in files)}")
    return files


def guest_script(out: Path, pytest_args: list[str], files: list[str] | None = None) -> str:
    """What the guest runs: create vcan0, then pytest writing only under ``out``."""
    py = shlex.quote(sys.executable)
    o = shlex.quote(str(out))
    args = " ".join(shlex.quote(a) for a in pytest_args)
    narrow = "-p tests.vm_can" if files else ""
    files_env = f"{FILES_ENV}={shlex.quote(os.pathsep.join(files))} " if files else ""
    return f"""set -u
echo "{GUEST_UP}: kernel $(uname -r)"
modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0 || {{ echo "vm_can: cannot create vcan0"; echo 3 > {o}/rc; exit 3; }}
ip -brief link show vcan0
{VIVID} && ls /dev/video* || echo "vm_can: cannot load vivid (the camera tests will skip)"
mkdir -p {o}/tmp
export PATH={shlex.quote(str(VENV_BIN))}:$PATH TMPDIR={o}/tmp HOME={o} PYTHONDONTWRITEBYTECODE=1 \\
    HYPOTHESIS_STORAGE_DIRECTORY={o}/hypothesis PYTHONUNBUFFERED=1
cd {shlex.quote(str(REPO))}
echo "vm_can: running pytest {args}"
{files_env}{py} -m pytest -p no:cacheprovider {narrow} --junitxml={o}/junit.xml -v {args} 2>&1 | tee {o}/pytest.log
rc=${{PIPESTATUS[0]}}
echo $rc > {o}/rc
echo "vm_can: guest pytest exit code $rc"
exit $rc
"""


def run_vm(kernel: Path, out: Path, pytest_args: list[str], *, files: list[str] | None, timeout_s: float,
           cpus: int, memory: str) -> int:
    script = out / "guest.sh"
    script.write_text(guest_script(out, pytest_args, files))
    vng = str(VENV_BIN / "vng") if (VENV_BIN / "vng").exists() else shutil.which("vng")
    cmd = [vng, "-r", str(kernel), "--disable-kvm", "--cpus", str(cpus), "--memory", memory,
           "--user", "root", f"--rwdir={out}", "--cwd", str(REPO), "--", f"bash {shlex.quote(str(script))}"]
    env = {**os.environ, "PATH": f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
    log(f"booting {kernel.name} with qemu (no KVM, {cpus} cpus, {memory}); results in {out}")
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env=env, text=True, errors="replace", start_new_session=True)
    try:
        return _follow(proc, t0, timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the vng/qemu group we started
            proc.wait()


def _follow(proc: subprocess.Popen, t0: float, timeout_s: float) -> int:
    """Echo the console, note when the guest is up, wait at most ``timeout_s``."""
    booted = threading.Event()

    def echo() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if not booted.is_set() and GUEST_UP in line:
                booted.set()
                log(f"guest booted in {time.monotonic() - t0:.1f} s")
            print(f"  | {line.rstrip()}", flush=True)

    reader = threading.Thread(target=echo, daemon=True)
    reader.start()
    try:
        rc = proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        log(f"timed out after {timeout_s:.0f} s: killing the VM")
        return 124
    reader.join(timeout=10)
    log(f"VM finished in {time.monotonic() - t0:.1f} s (vng exit code {rc})")
    if not booted.is_set():
        log("the guest never started the test script: see the console output above")
    return rc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.vm_can", description=__doc__.split("\n\n")[0])
    ap.add_argument("--pytest-args", default=f"-m '{DEFAULT_MARKS}' tests",
                    help=f'arguments for pytest in the guest (default: "-m \'{DEFAULT_MARKS}\' tests")')
    ap.add_argument("--kernel", help="kernel image to boot (default: the newest /boot/vmlinuz-*)")
    ap.add_argument("--out", help="results directory, writable by the guest (default: a new temporary directory)")
    ap.add_argument("--timeout", type=float, default=2400.0, help="seconds before the VM is killed (default 2400)")
    ap.add_argument("--all-files", action="store_true",
                    help="let the guest import every test module (default: only those the host found selected tests in)")
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--memory", default="1G")
    args = ap.parse_args(argv)

    kernel = find_kernel(args.kernel)
    missing = missing_requirements(kernel)
    if missing:
        for reason in missing:
            log(f"cannot start the VM: {reason}")
        return 2
    out = Path(args.out or tempfile.mkdtemp(prefix="handle-vm-can-")).resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "rc").unlink(missing_ok=True)
    pytest_args = shlex.split(args.pytest_args)
    files = None if args.all_files else selected_test_files(pytest_args)
    vm_rc = run_vm(kernel, out, pytest_args, files=files, timeout_s=args.timeout, cpus=args.cpus, memory=args.memory)
    rc_file = out / "rc"
    if not rc_file.exists():
        log(f"no result from the guest (vng exit code {vm_rc}): the VM did not run pytest")
        return vm_rc or 1
    rc = int(rc_file.read_text().strip() or 1)
    if rc == NO_TESTS:
        log("pytest in the guest collected no tests: failure")
        return 1
    log(f"guest pytest exit code {rc}; log {out / 'pytest.log'}, junit {out / 'junit.xml'}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
