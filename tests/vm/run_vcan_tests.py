#!/usr/bin/env python3
"""Run the ``@pytest.mark.vcan`` tests against a real SocketCAN ``vcan0``.

Usage: ``.venv/bin/python tests/vm/run_vcan_tests.py [pytest args...]`` (``make test-vcan``).

1. If the host can provide ``vcan0`` (it exists, or ``modprobe vcan`` + ``ip link add``
   work), run ``python -m pytest -m vcan ...`` right here.
2. Otherwise boot a tiny qemu VM (Debian's kernel, a busybox initramfs, the host root
   mounted read-only over 9p), create ``vcan0`` there and run the same pytest command in
   a chroot of the host root.  The guest's console is streamed to our stdout and we exit
   with the guest's pytest exit status.

Exit status: pytest's (5 = "no tests collected" is reported and kept as a failure);
2 on a harness error (missing tools, download failed); 3 when the VM failed to boot,
crashed or timed out.  See tests/vm/README.md.

Environment knobs:
  AMRBRIDGE_VM_DEBUG=1        show the kernel log and the guest's init trace
  AMRBRIDGE_VM_FORCE=1        use the VM even if the host could create vcan0
  AMRBRIDGE_VM_ACCEL=tcg      tcg (default) | kvm | auto (try kvm, fall back to tcg)
  AMRBRIDGE_VM_TIMEOUT=600    overall wall-clock limit for one VM run, seconds
  AMRBRIDGE_VM_BOOT_TIMEOUT=90  deadline for the guest's /init to report, seconds
  AMRBRIDGE_VM_KERNEL=linux-image-6.1.0-58-amd64  pin the Debian kernel package
  AMRBRIDGE_VM_SMP=2, AMRBRIDGE_VM_MEM=1024      guest CPUs / MiB
"""

from __future__ import annotations

import contextlib
import fcntl
import gzip
import hashlib
import json
import lzma
import os
import queue
import re
import shlex
import shutil
import signal
import stat
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
CACHE = REPO / ".cache" / "vm"
INIT_SH = HERE / "init.sh"
MARK = "AMRBRIDGE-VM:"
# Bump when the layout of a cached kernel build changes (forces a rebuild).
BUILD_FORMAT = 1

# Modules to put into the initramfs (plus their dependencies, resolved via modinfo).
REQUIRED_MODULES = ["virtio_pci", "9pnet_virtio", "9p", "can", "can_raw", "can_dev", "vcan"]
OPTIONAL_MODULES = ["can_bcm", "can_gw", "can_isotp", "can_j1939"]  # python-can's send_periodic uses BCM

APT_PACKAGES = {  # package -> predicate "already present"
    "qemu-system-x86": lambda: shutil.which("qemu-system-x86_64") is not None,
    "busybox-static": lambda: _static_busybox() is not None,
    "can-utils": lambda: shutil.which("candump") is not None and shutil.which("cansend") is not None,
}

EXIT_HARNESS = 2
EXIT_VM = 3
DEBUG = os.environ.get("AMRBRIDGE_VM_DEBUG", "") not in ("", "0")
T0 = time.monotonic()


class HarnessError(Exception):
    """A problem with the harness or the machine (not a test failure)."""

    exit_code = EXIT_HARNESS


class VMError(HarnessError):
    exit_code = EXIT_VM


class BootTimeout(VMError):
    pass


def log(msg: str) -> None:
    print(f"[vcan-vm {time.monotonic() - T0:6.1f}s] {msg}", file=sys.stderr, flush=True)


def env_int(name: str, default: int) -> int:
    try:
        return int(os.environ.get(name, default))
    except ValueError as exc:
        raise HarnessError(f"{name} must be an integer, got {os.environ[name]!r}") from exc


def run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, text=True, capture_output=True, **kw)


# --------------------------------------------------------------------------- ELF helpers
def _elf_sections(data: bytes) -> dict[str, bytes]:
    """Section name -> contents of a 64-bit little-endian ELF file."""
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        raise ValueError("not a 64-bit little-endian ELF")
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    hdrs = []
    for i in range(shnum):
        name, _type, _flags, _addr, off, size = struct.unpack_from("<IIQQQQ", data, shoff + i * shentsize)
        hdrs.append((name, off, size))
    _n, stroff, strsize = hdrs[shstrndx]
    strtab = data[stroff:stroff + strsize]
    out = {}
    for name, off, size in hdrs:
        end = strtab.find(b"\0", name)
        out[strtab[name:end].decode()] = data[off:off + size]
    return out


def _elf_has_interp(data: bytes) -> bool:
    phoff, = struct.unpack_from("<Q", data, 0x20)
    phentsize, phnum = struct.unpack_from("<HH", data, 0x36)
    return any(struct.unpack_from("<I", data, phoff + i * phentsize)[0] == 3 for i in range(phnum))  # PT_INTERP


def _static_busybox() -> Path | None:
    for cand in ("/bin/busybox", "/usr/bin/busybox", "/usr/sbin/busybox", "/sbin/busybox"):
        p = Path(cand)
        try:
            data = p.read_bytes()
        except OSError:
            continue
        if data[:4] == b"\x7fELF" and not _elf_has_interp(data):
            return p
    return None


# --------------------------------------------------------------------------- host vcan
def host_has_vcan() -> bool:
    """True if vcan0 exists (or could be created) and is up on this host."""
    sysfs = Path("/sys/class/net/vcan0")
    if not sysfs.exists():
        if os.geteuid() != 0 or not shutil.which("ip"):
            return False
        if shutil.which("modprobe"):
            run(["modprobe", "vcan"])
        if run(["ip", "link", "add", "dev", "vcan0", "type", "vcan"]).returncode != 0:
            return False
        log("created vcan0 on the host")
    if not int((sysfs / "flags").read_text(), 16) & 0x1 and (  # not IFF_UP
        os.geteuid() != 0 or run(["ip", "link", "set", "up", "vcan0"]).returncode != 0
    ):
        log("vcan0 exists on the host but is down and cannot be brought up")
        return False
    return True


def pytest_cmd(python: str, args: list[str]) -> list[str]:
    return [python, "-m", "pytest", "-m", "vcan", *args]


def report_rc(rc: int, where: str) -> int:
    if rc == 5:
        log(f"FAIL: pytest collected no vcan tests ({where}) - exit 5 counts as a failure")
    elif rc != 0:
        log(f"pytest failed ({where}) with exit status {rc}")
    else:
        log(f"vcan tests passed ({where}) in {time.monotonic() - T0:.1f}s")
    return rc


# --------------------------------------------------------------------------- apt
class Apt:
    def __init__(self) -> None:
        self.updated = False

    def _require_root(self, what: str) -> None:
        if os.geteuid() != 0:
            raise HarnessError(f"{what} needs root (apt-get). Run as root, or install: "
                               f"apt-get install -y --no-install-recommends {' '.join(APT_PACKAGES)}")

    def update(self) -> None:
        if self.updated:
            return
        self._require_root("apt-get update")
        log("apt-get update")
        r = run(["apt-get", "update"], env=self.env())
        if r.returncode != 0:
            raise HarnessError(f"apt-get update failed:\n{r.stdout}{r.stderr}")
        self.updated = True

    @staticmethod
    def env() -> dict[str, str]:
        return {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}

    def ensure_packages(self) -> None:
        missing = [pkg for pkg, present in APT_PACKAGES.items() if not present()]
        if not missing:
            return
        self._require_root(f"installing {' '.join(missing)}")
        self.update()
        log(f"apt-get install {' '.join(missing)}")
        r = run(["apt-get", "install", "-y", "--no-install-recommends", *missing], env=self.env())
        if r.returncode != 0:
            raise HarnessError(f"apt-get install {' '.join(missing)} failed:\n{r.stdout}{r.stderr}")
        still = [pkg for pkg, present in APT_PACKAGES.items() if not present()]
        if still:
            raise HarnessError(f"installed {missing} but still missing: {still}")

    def kernel_package(self) -> str | None:
        """Name of the kernel package linux-image-amd64 points to (None: apt knows nothing)."""
        pinned = os.environ.get("AMRBRIDGE_VM_KERNEL")
        if pinned:
            return pinned
        r = run(["apt-cache", "depends", "linux-image-amd64"])
        m = re.search(r"Depends:\s*<?(linux-image-[0-9][^\s>]*)", r.stdout)
        return m.group(1) if m else None

    def download(self, pkg: str, dest: Path) -> Path:
        self._require_root(f"downloading {pkg}")
        dest.mkdir(parents=True, exist_ok=True)
        log(f"apt-get download {pkg}")
        r = run(["apt-get", "download", pkg], cwd=dest, env=self.env())
        if r.returncode != 0:
            raise HarnessError(f"apt-get download {pkg} failed:\n{r.stdout}{r.stderr}")
        debs = sorted(dest.glob(f"{pkg}_*.deb"))
        if not debs:
            raise HarnessError(f"apt-get download {pkg} produced no .deb in {dest}")
        return debs[-1]


# --------------------------------------------------------------------------- kernel build
def _norm(name: str) -> str:
    return name.replace("-", "_")


def _read_module(path: Path) -> bytes:
    data = path.read_bytes()
    if path.name.endswith(".xz"):
        return lzma.decompress(data)
    if path.name.endswith(".gz"):
        return gzip.decompress(data)
    if path.name.endswith(".zst"):
        if not shutil.which("zstd"):
            raise HarnessError(f"{path.name} is zstd-compressed; apt-get install zstd")
        return subprocess.run(["zstd", "-dc", str(path)], capture_output=True, check=True).stdout
    return data


def extract_vmlinux(bzimage: bytes) -> bytes | None:
    """The uncompressed kernel ELF inside a bzImage (XZ payload), or None."""
    pos = bzimage.find(b"\xfd7zXZ\x00")
    while pos >= 0:
        dec = lzma.LZMADecompressor(format=lzma.FORMAT_XZ)
        try:
            out = dec.decompress(bzimage[pos:])  # trailing bytes end up in dec.unused_data
        except lzma.LZMAError:
            out = b""
        if dec.eof and out[:4] == b"\x7fELF":
            return out
        pos = bzimage.find(b"\xfd7zXZ\x00", pos + 1)
    return None


def build_kernel(apt: Apt, pkg: str, kdir: Path) -> None:
    """Download + unpack the kernel package, keep the kernel and the modules we need."""
    work = kdir.parent / f".{kdir.name}.build-{os.getpid()}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    try:
        deb = apt.download(pkg, work / "dl")
        log(f"dpkg-deb -x {deb.name}")
        root = work / "pkg"
        r = run(["dpkg-deb", "-x", str(deb), str(root)])
        if r.returncode != 0:
            raise HarnessError(f"dpkg-deb -x {deb} failed:\n{r.stderr}")
        vmlinuz = sorted((root / "boot").glob("vmlinuz-*"))
        moddirs = sorted((root / "lib" / "modules").glob("*"))
        if not vmlinuz or not moddirs:
            raise HarnessError(f"{deb.name} has no boot/vmlinuz-* or lib/modules/*")
        kver = moddirs[-1].name
        out = work / "out"
        (out / "modules").mkdir(parents=True)
        shutil.copy2(vmlinuz[-1], out / "vmlinuz")
        vmlinux = extract_vmlinux(vmlinuz[-1].read_bytes())
        if vmlinux:
            (out / "vmlinux").write_bytes(vmlinux)
        order = resolve_modules(moddirs[-1], out / "modules")
        (out / "modules.order").write_text("".join(f"{m}\n" for m in order))
        (out / "manifest.json").write_text(json.dumps({
            "format": BUILD_FORMAT, "package": pkg, "deb": deb.name, "kver": kver,
            "modules": order, "vmlinux": bool(vmlinux), "built": time.strftime("%F %T"),
        }, indent=1))
        shutil.rmtree(kdir, ignore_errors=True)
        out.rename(kdir)
        log(f"kernel {kver}: {len(order)} modules, vmlinux {'extracted' if vmlinux else 'not found'}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def resolve_modules(moddir: Path, dest: Path) -> list[str]:
    """Copy (decompressed) the wanted modules and their deps to dest; return the load order."""
    files: dict[str, Path] = {}
    for p in (moddir / "kernel").rglob("*.ko*"):
        files[_norm(re.sub(r"\.ko(\.\w+)?$", "", p.name))] = p
    builtin = set()
    bfile = moddir / "modules.builtin"
    if bfile.exists():
        builtin = {_norm(Path(line.strip()).name.removesuffix(".ko")) for line in bfile.read_text().split()}

    order: list[str] = []
    done: set[str] = set()

    def visit(name: str, required: bool, stack: tuple[str, ...] = ()) -> None:
        name = _norm(name)
        if name in done or name in builtin:
            return
        if name in stack:
            raise HarnessError(f"module dependency cycle: {' -> '.join(stack + (name,))}")
        if name not in files:
            if required:
                raise HarnessError(f"kernel module {name} not found in {moddir}")
            return
        data = _read_module(files[name])
        info = _elf_sections(data).get(".modinfo", b"")
        deps = next((kv[8:].decode() for kv in info.split(b"\0") if kv.startswith(b"depends=")), "")
        for dep in filter(None, deps.split(",")):
            visit(dep, True, stack + (name,))
        fname = f"{name}.ko"
        (dest / fname).write_bytes(data)
        order.append(fname)
        done.add(name)

    for m in REQUIRED_MODULES:
        visit(m, True)
    for m in OPTIONAL_MODULES:
        visit(m, False)
    return order


# --------------------------------------------------------------------------- initramfs
def cpio_newc(entries: list[tuple[str, int, bytes, int]]) -> bytes:
    """entries: (path, mode, data, rdev) -> a newc cpio archive."""
    out = bytearray()
    for ino, (name, mode, data, rdev) in enumerate([*entries, ("TRAILER!!!", 0, b"", 0)], start=1):
        nb = name.encode() + b"\0"
        hdr = "070701" + "".join(f"{v:08x}" for v in (
            ino if name != "TRAILER!!!" else 0, mode, 0, 0, 1 if not stat.S_ISDIR(mode) else 2, 0,
            len(data), 0, 0, os.major(rdev), os.minor(rdev), len(nb), 0))
        out += hdr.encode() + nb
        out += b"\0" * (-len(out) % 4)
        out += data
        out += b"\0" * (-len(out) % 4)
    return bytes(out)


def build_initramfs(kdir: Path) -> Path:
    busybox = _static_busybox()
    if busybox is None:
        raise HarnessError("no static busybox found (apt-get install busybox-static)")
    bb = busybox.read_bytes()
    init = INIT_SH.read_bytes()
    order = (kdir / "modules.order").read_text().split()
    key = hashlib.sha256(bb + init + "\n".join(order).encode()).hexdigest()[:16]
    target = kdir / f"initramfs-{key}.cpio"
    if target.exists():
        return target
    d, x, f = stat.S_IFDIR | 0o755, stat.S_IFREG | 0o755, stat.S_IFREG | 0o644
    entries = [(p, d, b"", 0) for p in ("bin", "sbin", "dev", "proc", "sys", "tmp", "run", "mnt",
                                        "mnt/root", "mnt/share", "lib", "lib/modules")]
    entries += [
        ("dev/console", stat.S_IFCHR | 0o600, b"", os.makedev(5, 1)),
        ("dev/null", stat.S_IFCHR | 0o666, b"", os.makedev(1, 3)),
        ("bin/busybox", x, bb, 0),
        ("bin/sh", stat.S_IFLNK | 0o777, b"busybox", 0),
        ("init", x, init, 0),
        ("lib/modules/modules.order", f, "".join(f"{m}\n" for m in order).encode(), 0),
    ]
    entries += [(f"lib/modules/{m}", f, (kdir / "modules" / m).read_bytes(), 0) for m in order]
    tmp = target.with_suffix(f".tmp{os.getpid()}")
    tmp.write_bytes(cpio_newc(entries))
    tmp.rename(target)
    for old in kdir.glob("initramfs-*.cpio"):
        if old != target:
            old.unlink(missing_ok=True)
    log(f"built {target.relative_to(REPO)} ({target.stat().st_size // 1024} KiB)")
    return target


@contextlib.contextmanager
def cache_lock():
    CACHE.mkdir(parents=True, exist_ok=True)
    with open(CACHE / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        yield


def _valid_build(kdir: Path) -> bool:
    try:
        return json.loads((kdir / "manifest.json").read_text()).get("format") == BUILD_FORMAT
    except (OSError, ValueError):
        return False


def prepare_artefacts(apt: Apt) -> tuple[Path, Path]:
    """-> (kernel build dir, initramfs).  Uses the cache when it can."""
    with cache_lock():
        pkg = apt.kernel_package()
        cached = sorted((p for p in CACHE.glob("linux-image-*") if _valid_build(p)),
                        key=lambda p: p.stat().st_mtime)
        if pkg is None and not cached:
            apt.update()
            pkg = apt.kernel_package()
            if pkg is None:
                raise HarnessError("apt-cache knows no linux-image-amd64 (is this Debian?); "
                                   "set AMRBRIDGE_VM_KERNEL=linux-image-<version>-amd64")
        if pkg is None:  # apt has no lists (offline?): the newest cached build will do
            kdir = cached[-1]
        elif _valid_build(CACHE / pkg):
            kdir = CACHE / pkg
        else:
            kdir = None
            try:
                build_kernel(apt, pkg, CACHE / pkg)
                kdir = CACHE / pkg
            except HarnessError as exc:
                if os.environ.get("AMRBRIDGE_VM_KERNEL"):
                    raise
                err = exc
                if not apt.updated:
                    # The lists may be stale (the package left the mirror): refresh once.
                    log(f"{exc}\nretrying after apt-get update")
                    try:
                        apt.update()
                        pkg = apt.kernel_package() or pkg
                        if not _valid_build(CACHE / pkg):
                            build_kernel(apt, pkg, CACHE / pkg)
                        kdir = CACHE / pkg
                    except HarnessError as exc2:
                        err = exc2
                if kdir is None:
                    if not cached:
                        raise err from None
                    log(f"{err}\nusing the cached {cached[-1].name} instead")
                    kdir = cached[-1]
        if kdir in cached:
            log(f"cached kernel {kdir.relative_to(REPO)}")
        return kdir, build_initramfs(kdir)


# --------------------------------------------------------------------------- the VM
_SHUTDOWN_NOISE = re.compile(r"^\[\s*[0-9.]+\] reboot: Power down$")


class Console(threading.Thread):
    """Streams qemu's serial console to stdout; forwards marker lines to a queue."""

    def __init__(self, stream, events: queue.Queue) -> None:
        super().__init__(daemon=True)
        self.stream, self.events = stream, events
        self.tail: list[str] = []  # last lines, for error reports

    def run(self) -> None:
        fd = self.stream.fileno()
        pending, midline = "", False
        out = sys.stdout
        raw_log = os.environ.get("AMRBRIDGE_VM_CONSOLE_LOG")
        raw = open(raw_log, "wb") if raw_log else None  # noqa: SIM115
        while True:
            try:
                chunk = os.read(fd, 65536)
            except OSError:
                chunk = b""
            if not chunk:
                break
            if raw:
                raw.write(chunk)
                raw.flush()
            text = pending + chunk.decode("utf-8", "replace").replace("\r\n", "\n")
            *lines, pending = text.split("\n")
            for line in lines:
                if midline:
                    out.write(line + "\n")
                    midline = False
                else:
                    self._line(line)
            # A partial line: print it now (pytest's progress dots) unless it may be a marker
            # or a kernel message (those are filtered line by line).
            # (A trailing "\r" is held back: it may be the first half of "\r\n".)
            if pending and (midline or not (MARK.startswith(pending) or pending.startswith((MARK, "[")))):
                keep = "\r" if pending.endswith("\r") else ""
                out.write(pending[:len(pending) - len(keep)])
                midline, pending = True, keep
            out.flush()
        if pending:
            self._line(pending)
        if raw:
            raw.close()
        self.events.put(("eof", ""))

    def _line(self, line: str) -> None:
        line = line.rstrip("\r")
        self.tail = (self.tail + [line])[-40:]
        if line.startswith(MARK):
            msg = line[len(MARK):].strip()
            self.events.put(("mark", msg))
            if DEBUG or msg.startswith(("FATAL", "warning")):
                log(f"guest: {msg}")
        elif DEBUG or not _SHUTDOWN_NOISE.search(line):
            sys.stdout.write(line + "\n")


def kvm_usable() -> bool:
    return os.access("/dev/kvm", os.R_OK | os.W_OK)


def qemu_command(kernel: Path, initrd: Path, share: Path, accel: str) -> list[str]:
    cmdline = "console=ttyS0 panic=-1 oops=panic reboot=t rdinit=/init tsc=reliable"
    cmdline += " loglevel=7 amrbridge.debug=1" if DEBUG else " quiet loglevel=3"
    cmdline += f" amrbridge.rootcache={os.environ.get('AMRBRIDGE_VM_ROOT_CACHE', 'loose')}"
    smp = env_int("AMRBRIDGE_VM_SMP", 2)
    cmd = [
        "qemu-system-x86_64", "-nodefaults", "-no-reboot", "-display", "none",
        "-machine", os.environ.get("AMRBRIDGE_VM_MACHINE", "pc"),
        "-m", str(env_int("AMRBRIDGE_VM_MEM", 1024)), "-smp", str(smp),
        "-serial", "stdio", "-monitor", "none",
        "-kernel", str(kernel), "-initrd", str(initrd), "-append", cmdline,
        "-virtfs", "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap",
        "-virtfs", f"local,path={share},mount_tag=results,security_model=none,multidevs=remap",
    ]
    if accel == "kvm":
        cmd += ["-accel", "kvm", "-cpu", "host"]
    else:
        cmd += ["-accel", "tcg,thread=multi" if smp > 1 else "tcg", "-cpu", "max"]
    return cmd


def keep_paths() -> list[str]:
    """Host paths the chroot needs that the guest's tmpfs /tmp and /run would hide."""
    python = Path(sys.executable).absolute()
    wanted = {REPO, python.parent.parent, python.resolve().parent.parent,
              Path(sys.prefix), Path(sys.base_prefix)}
    hidden = [p for p in wanted if p.parts[1:2] in (("tmp",), ("run",)) and p.is_dir()]
    # Outermost first; a path inside another kept one needs no bind of its own.
    hidden.sort(key=lambda p: len(p.parts))
    out: list[Path] = []
    for p in hidden:
        if not any(p == q or q in p.parents for q in out):
            out.append(p)
    return [str(p) for p in out]


def guest_script(args: list[str], collect_files: list[str]) -> str:
    python = Path(sys.executable).absolute()  # the venv's python (not resolved: keep the venv)
    venv_bin = python.parent
    env = {
        "PATH": f"{venv_bin}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "HOME": "/tmp", "TMPDIR": "/tmp", "USER": "root", "LANG": "C.UTF-8", "TERM": "dumb",
        "PYTHONDONTWRITEBYTECODE": "1", "PYTHONUNBUFFERED": "1",
        "HYPOTHESIS_STORAGE_DIRECTORY": "/tmp/.hypothesis", "XDG_CACHE_HOME": "/tmp/.cache",
        "MPLCONFIGDIR": "/tmp/.mpl", "MPLBACKEND": "Agg", "AMRBRIDGE_IN_VM": "1",
    }
    if os.environ.get("VIRTUAL_ENV") or (venv_bin.parent / "pyvenv.cfg").exists():
        env["VIRTUAL_ENV"] = str(venv_bin.parent)
    for k, v in os.environ.items():  # let callers tune pytest / the tests
        if k.startswith(("AMRBRIDGE_", "PYTEST_", "HYPOTHESIS_PROFILE")) and k not in env:
            env[k] = v
    if sys.stdout.isatty():
        env["PY_COLORS"] = "1"
    plugin: list[str] = []
    if collect_files:
        env["PYTHONPATH"] = str(HERE)
        env["AMRBRIDGE_VM_COLLECT_FILES"] = os.pathsep.join(collect_files)
        plugin = ["-p", "vm_collect_filter"]
    inner = " ".join(shlex.quote(a) for a in
                     ["cd", str(REPO)]) + " && exec " + " ".join(
        shlex.quote(a) for a in pytest_cmd(str(python), ["-p", "no:cacheprovider", *plugin, *args]))
    envs = " ".join(shlex.quote(f"{k}={v}") for k, v in env.items())
    trace = "set -x\n" if DEBUG else ""
    return (f"#!/bin/sh\n# generated by {Path(__file__).name}\n{trace}"
            f"echo 'AMRBRIDGE-VM: pytest start'\n"
            f"exec chroot /mnt/root /usr/bin/env -i {envs} /bin/sh -c {shlex.quote(inner)}\n")


def run_vm_once(kernel: Path, initrd: Path, args: list[str], collect_files: list[str], accel: str,
                boot_timeout: float, timeout: float) -> int:
    share = Path(tempfile.mkdtemp(prefix="amrbridge-vm-"))
    proc = None
    try:
        os.chmod(share, 0o755)
        (share / "guest.sh").write_text(guest_script(args, collect_files))
        (share / "keep_paths").write_text("".join(f"{p}\n" for p in keep_paths()))
        cmd = qemu_command(kernel, initrd, share, accel)
        if DEBUG:
            log("qemu: " + " ".join(shlex.quote(c) for c in cmd))
        log(f"booting {kernel.name} ({accel}); boot deadline {boot_timeout:.0f}s, timeout {timeout:.0f}s")
        start = time.monotonic()
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, start_new_session=True)
        events: queue.Queue = queue.Queue()
        console = Console(proc.stdout, events)
        console.start()
        booted = False
        marks: dict[str, float] = {}
        while True:
            limit = timeout if booted else boot_timeout
            try:
                kind, msg = events.get(timeout=max(0.05, limit - (time.monotonic() - start)))
            except queue.Empty as exc:
                what = "booted but did not finish" if booted else "did not reach /init"
                tail = "\n".join(console.tail[-20:]) or "(no console output)"
                raise (VMError if booted else BootTimeout)(
                    f"VM {what} within {limit:.0f}s "
                    f"({'AMRBRIDGE_VM_TIMEOUT' if booted else 'AMRBRIDGE_VM_BOOT_TIMEOUT'}; "
                    f"accel={accel}, kernel={kernel.name}); "
                    f"last console lines:\n{tail}\n(rerun with AMRBRIDGE_VM_DEBUG=1 for the kernel log)") from exc
            now = time.monotonic() - start
            if kind == "eof":
                break
            word = msg.split()[0] if msg else ""
            marks.setdefault(word, now)
            if word == "init" and not booted:
                booted = True
                log(f"guest /init reached after {now:.1f}s wall ({msg.split()[-1]} guest uptime)")
            elif word == "pytest":
                log(f"guest ready after {now:.1f}s wall; running pytest")
            elif word == "exit":
                log(f"pytest done after {now - marks.get('pytest', now):.1f}s; powering off")
        try:
            qrc = proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            qrc = None
        elapsed = time.monotonic() - start
        status = share / "exit_status"
        if status.exists():
            rc = int(status.read_text().strip() or 1)
            log(f"VM finished in {elapsed:.1f}s wall (pytest {elapsed - marks.get('pytest', 0):.1f}s)")
            return rc
        fatal = (share / "fatal").read_text().strip() if (share / "fatal").exists() else ""
        tail = "\n".join(console.tail[-20:]) or "(no console output)"
        if not booted:
            raise BootTimeout(f"qemu exited ({qrc}) before /init ran (accel={accel}, kernel={kernel.name}):"
                              f"\n{tail}")
        raise VMError(f"VM stopped without a pytest exit status (qemu rc {qrc})"
                      f"{': ' + fatal if fatal else ''}; last console lines:\n{tail}")
    finally:
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        shutil.rmtree(share, ignore_errors=True)


def host_collect(args: list[str]) -> tuple[int, list[str]]:
    """Collect the selection on the host (fast): -> (pytest rc, test files holding it)."""
    cmd = [*pytest_cmd(sys.executable, args), "--collect-only", "-q", "-p", "no:cacheprovider"]
    # Bytecode writing is switched on for this run: it primes __pycache__ with pytest's
    # assertion-rewritten modules (the test files and conftests, but also all of hypothesis
    # and pytest-asyncio, which pytest rewrites as plugins).  The VM reads them through 9p
    # instead of rewriting ~80 modules at TCG speed on every run (~10 s).
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    try:
        r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env, timeout=300)
    except subprocess.TimeoutExpired:
        log("host-side collection timed out; the VM collects everything itself")
        return 2, []
    files = []
    for line in r.stdout.splitlines():
        # "-q": "path.py::test_id"; "-qq" (the caller passed -q too): "path.py: 4"
        m = re.match(r"^(\S+?\.py)(::|: \d+$)", line)
        if m:
            f = str((REPO / m.group(1)).absolute())
            if f not in files:
                files.append(f)
    if r.returncode == 5:
        log("host-side collection: " + " ".join(r.stdout.strip().splitlines()[-1:]))
    if r.returncode not in (0, 5):
        log(f"host-side collection failed (rc {r.returncode}); the VM collects everything itself:\n"
            + "\n".join(r.stdout.splitlines()[-15:]))
    elif r.returncode == 0 and not files:
        log("could not parse the host-side collection; the VM collects everything itself")
        return 2, files
    return r.returncode, files


def run_in_vm(args: list[str]) -> int:
    collect_files: list[str] = []
    if os.environ.get("AMRBRIDGE_VM_FULL_COLLECT", "") in ("", "0"):
        rc, collect_files = host_collect(args)
        if rc == 5:
            log("pytest collected no vcan tests on the host; not booting the VM")
            return report_rc(5, "host-side collection")
        if rc != 0:
            collect_files = []
        else:
            log(f"{len(collect_files)} test file(s) hold the vcan selection")
    apt = Apt()
    apt.ensure_packages()
    kdir, initrd = prepare_artefacts(apt)
    accel_pref = os.environ.get("AMRBRIDGE_VM_ACCEL", "tcg")
    if accel_pref not in ("tcg", "kvm", "auto"):
        raise HarnessError("AMRBRIDGE_VM_ACCEL must be tcg, kvm or auto")
    accels = ["tcg"] if accel_pref == "tcg" else ["kvm"] if accel_pref == "kvm" else (
        ["kvm", "tcg"] if kvm_usable() else ["tcg"])
    # Prefer the uncompressed ELF (skips the bzImage decompressor, slow under TCG) unless
    # a previous run found that it does not boot while the bzImage does.
    bootinfo_f = kdir / "boot.json"
    try:
        bootinfo = json.loads(bootinfo_f.read_text())
    except (OSError, ValueError):
        bootinfo = {}
    kernels = [kdir / "vmlinuz"]
    image = os.environ.get("AMRBRIDGE_VM_IMAGE", "")  # vmlinux | vmlinuz: force one
    if image == "vmlinux" or (not image and (kdir / "vmlinux").exists() and bootinfo.get("vmlinux") is not False):
        kernels.insert(0, kdir / "vmlinux")
    if image == "vmlinux":
        kernels = kernels[:1]
    timeout = env_int("AMRBRIDGE_VM_TIMEOUT", 600)
    boot_timeout = env_int("AMRBRIDGE_VM_BOOT_TIMEOUT", 90)
    deadline = time.monotonic() + timeout
    errors = []
    for accel in accels:
        vmlinux_failed = False
        for kernel in kernels:
            remaining = deadline - time.monotonic()
            if errors and remaining < 20:  # not worth another attempt
                errors.append(f"overall timeout ({timeout}s) used up")
                break
            # In "auto" mode KVM is only a probe: give up on it early.
            bt = min(boot_timeout, 15) if accel == "kvm" and len(accels) > 1 else boot_timeout
            try:
                rc = run_vm_once(kernel, initrd, args, collect_files, accel, min(bt, remaining), remaining)
            except BootTimeout as exc:
                log(f"boot failed: {exc}")
                errors.append(str(exc))
                vmlinux_failed = vmlinux_failed or kernel.name == "vmlinux"
                continue
            if accel == "tcg" and not image:
                verdict = kernel.name == "vmlinux" or (not vmlinux_failed and bootinfo.get("vmlinux"))
                if bootinfo.get("vmlinux") != verdict and (kdir / "vmlinux").exists():
                    if not verdict:
                        log("the bzImage boots but the extracted vmlinux does not: using the bzImage from now on")
                    bootinfo["vmlinux"] = verdict
                    with contextlib.suppress(OSError):
                        bootinfo_f.write_text(json.dumps(bootinfo))
            return report_rc(rc, f"in the VM, {accel}")
    raise VMError("the test VM did not boot:\n" + "\n---\n".join(errors))


def main(argv: list[str]) -> int:
    # make/CI stop us with SIGTERM: unwind (the finally blocks kill qemu, remove temp dirs).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        if os.environ.get("AMRBRIDGE_VM_FORCE", "") in ("", "0") and host_has_vcan():
            log("vcan0 is available on the host: running pytest here")
            rc = subprocess.call(pytest_cmd(sys.executable, argv), cwd=REPO)
            return report_rc(rc, "on the host")
        log("no vcan on this host kernel: running the vcan tests in a qemu VM")
        return run_in_vm(argv)
    except HarnessError as exc:
        log(f"ERROR: {exc}")
        return exc.exit_code
    except KeyboardInterrupt:
        log("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
