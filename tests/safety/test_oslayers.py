"""The child's OS layers (:mod:`lamarl.functions.safety.oslayers`): rlimits, Landlock, and the seccomp filter.

The seccomp program is checked twice: here on every host by a small classic-BPF interpreter over a table of
system calls, and in a live child (where the kernel supports it) by :func:`sandbox_probe.probe_child`.
"""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from safety_cases import FAST, children_of_me, make_snapshots, sandbox_processes
from sandbox_probe import probe_child

from lamarl.functions.api import Snapshot
from lamarl.functions.safety import Limits, ResourceLimit, check_functions
from lamarl.functions.safety.oslayers import _SECCOMP_TABLES, _bpf_program


@pytest.fixture(scope="module")
def snapshots() -> list[Snapshot]:
    return make_snapshots()


# ----------------------------------------------------------------------------------------------- seccomp program
LD, JEQ, JGE, JSET, RET = 0x20, 0x15, 0x35, 0x45, 0x06  # BPF_LD|W|ABS, BPF_JMP|JEQ|K, ...|JGE|K, ...|JSET|K, BPF_RET|K
ALLOW, KILL, EPERM, ENOSYS = 0x7FFF0000, 0x80000000, 0x00050001, 0x00050026
AUDIT_ARCH = {"x86_64": 0xC000003E, "aarch64": 0xC00000B7, "i386": 0x40000003}
CLONE_THREAD_FLAGS = 0x3D0F00  # what pthread_create passes (CLONE_VM|CLONE_FS|...|CLONE_THREAD|...)
SIGCHLD = 17  # fork() as clone(SIGCHLD)
O_RDONLY, O_WRONLY, O_RDWR, O_CREAT, O_TRUNC, O_APPEND, O_CLOEXEC = 0, 0o1, 0o2, 0o100, 0o1000, 0o2000, 0o2000000


def run_bpf(program: list[tuple[int, int, int, int]], arch: str, nr: int, *args: int) -> int:
    """The verdict of a classic BPF ``program`` on ``struct seccomp_data`` (little-endian: both arches)."""
    data = struct.pack("<iIQ6Q", nr, AUDIT_ARCH[arch], 0, *args, *[0] * (6 - len(args)))
    acc, pc = 0, 0
    while True:
        code, jt, jf, k = program[pc]
        if code == RET:
            return k
        if code == LD:
            (acc,) = struct.unpack_from("<I", data, k)
            pc += 1
            continue
        taken = {JEQ: acc == k, JGE: acc >= k, JSET: acc & k != 0}[code]
        pc += 1 + (jt if taken else jf)


@pytest.mark.parametrize("arch", sorted(_SECCOMP_TABLES))
def test_bpf_program_is_well_formed(arch):
    program = _bpf_program(arch)
    assert len(program) <= 4096  # BPF_MAXINSNS
    assert program[-1] == (RET, 0, 0, ALLOW)
    for pc, (code, jt, jf, k) in enumerate(program):
        assert code in (LD, JEQ, JGE, JSET, RET), (pc, code)
        assert 0 <= jt <= 255 and 0 <= jf <= 255 and 0 <= k < 2**32
        if code in (JEQ, JGE, JSET):
            assert pc + 1 + max(jt, jf) < len(program)  # forward jumps only, inside the program
        elif code == LD:
            assert k % 4 == 0 and k < 64  # a 32-bit word of struct seccomp_data


@pytest.mark.parametrize(
    "arch, nr, args, verdict",
    [
        # x86_64: everyday calls pass
        ("x86_64", 0, (), ALLOW),  # read
        ("x86_64", 1, (), ALLOW),  # write (to the pipes it already holds)
        ("x86_64", 9, (), ALLOW),  # mmap
        ("x86_64", 202, (), ALLOW),  # futex
        # processes, exec, network, signals, files: EPERM
        ("x86_64", 57, (), EPERM),  # fork
        ("x86_64", 58, (), EPERM),  # vfork
        ("x86_64", 59, (), EPERM),  # execve
        ("x86_64", 322, (), EPERM),  # execveat
        ("x86_64", 41, (), EPERM),  # socket
        ("x86_64", 42, (), EPERM),  # connect
        ("x86_64", 62, (), EPERM),  # kill
        ("x86_64", 87, (), EPERM),  # unlink
        ("x86_64", 82, (), EPERM),  # rename
        ("x86_64", 90, (), EPERM),  # chmod
        ("x86_64", 101, (), EPERM),  # ptrace
        ("x86_64", 317, (), EPERM),  # seccomp: no second filter
        # clone: threads only; clone3 and openat2 answer ENOSYS so that libc falls back to the checked calls
        ("x86_64", 56, (CLONE_THREAD_FLAGS,), ALLOW),
        ("x86_64", 56, (SIGCHLD,), EPERM),
        ("x86_64", 435, (), ENOSYS),  # clone3
        ("x86_64", 437, (), ENOSYS),  # openat2
        # open (flags: arg 1) and openat (flags: arg 2): read-only
        ("x86_64", 2, (0, O_RDONLY | O_CLOEXEC), ALLOW),
        ("x86_64", 2, (0, O_WRONLY), EPERM),
        ("x86_64", 2, (0, O_CREAT), EPERM),
        ("x86_64", 257, (0, 0, O_RDONLY), ALLOW),
        ("x86_64", 257, (0, 0, O_RDWR), EPERM),
        ("x86_64", 257, (0, 0, O_TRUNC), EPERM),
        ("x86_64", 257, (0, 0, O_APPEND), EPERM),
        # prlimit64: queries only (new_limit, arg 2, NULL in both halves)
        ("x86_64", 302, (0, 9, 0, 0x7FFC0000), ALLOW),
        ("x86_64", 302, (0, 9, 0x7FFC0000, 0), EPERM),
        ("x86_64", 302, (0, 9, 1 << 32, 0), EPERM),
        # the x32 ABI (syscall numbers with bit 30 set) and any other architecture
        ("x86_64", 0x40000000 | 0, (), EPERM),
        ("x86_64", 0x40000000 | 59, (), EPERM),
        # aarch64: the same rules under its own numbers (no open, only openat)
        ("aarch64", 63, (), ALLOW),  # read
        ("aarch64", 222, (), ALLOW),  # mmap
        ("aarch64", 221, (), EPERM),  # execve
        ("aarch64", 198, (), EPERM),  # socket
        ("aarch64", 129, (), EPERM),  # kill
        ("aarch64", 35, (), EPERM),  # unlinkat
        ("aarch64", 220, (CLONE_THREAD_FLAGS,), ALLOW),
        ("aarch64", 220, (SIGCHLD,), EPERM),
        ("aarch64", 435, (), ENOSYS),  # clone3
        ("aarch64", 56, (0, 0, O_RDONLY), ALLOW),  # openat
        ("aarch64", 56, (0, 0, O_WRONLY), EPERM),
        ("aarch64", 261, (0, 9, 0, 0x7FFC0000), ALLOW),  # prlimit64 query
        ("aarch64", 261, (0, 9, 0x7FFC0000, 0), EPERM),
    ],
)
def test_bpf_verdicts(arch, nr, args, verdict):
    assert run_bpf(_bpf_program(arch), arch, nr, *args) == verdict


@pytest.mark.parametrize("arch", sorted(_SECCOMP_TABLES))
def test_bpf_denies_every_listed_call_and_kills_on_a_foreign_arch(arch):
    program = _bpf_program(arch)
    for nr in _SECCOMP_TABLES[arch][1]:
        assert run_bpf(program, arch, nr) == EPERM, nr
    for other in set(AUDIT_ARCH) - {arch}:  # e.g. int 0x80 (i386) from an x86_64 process
        for nr in (0, 1, 11, 59):
            assert run_bpf(program, other, nr) == KILL, (other, nr)


# ----------------------------------------------------------------------------------------------- in a live child
def test_sandbox_os_layers(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-secret-for-test")
    target = tmp_path / "escaped.txt"
    probe = f"""
import os, socket, subprocess
out = {{"env_keys": sorted(os.environ), "cwd": os.getcwd()}}
def attempt(name, fn):
    try:
        fn()
        out[name] = "allowed"
    except OSError as e:
        out[name] = e.errno
attempt("socket", lambda: socket.socket())
attempt("write_abs", lambda: open({str(target)!r}, "w"))
attempt("write_rel", lambda: open("relative.txt", "w"))
attempt("exec", lambda: subprocess.run(["/bin/true"]))
attempt("fork", lambda: os._exit(0) if os.fork() == 0 else None)
attempt("kill_self", lambda: os.kill(os.getpid(), 0))
attempt("unlink", lambda: os.unlink("/nonexistent-lamarl"))
attempt("read_stdlib", lambda: open(os.__file__).read())
attempt("read_parent_environ", lambda: open("/proc/%d/environ" % os.getppid(), "rb").read())
attempt("read_etc", lambda: open("/etc/passwd").read())
out["relative_exists"] = os.path.exists("relative.txt")
result = out
"""
    report = probe_child(probe, FAST)
    assert report["error"] is None, report
    result = report["result"]
    assert "OPENAI_API_KEY" not in result["env_keys"]
    assert not any("KEY" in k or "TOKEN" in k or "SECRET" in k for k in result["env_keys"])
    assert Path(result["cwd"]).name.startswith("lamarl-sandbox-") and not Path(result["cwd"]).exists()
    assert result["read_stdlib"] == "allowed"  # numpy's lazy imports keep working
    assert result["write_abs"] != "allowed" and result["write_rel"] != "allowed"
    assert not target.exists() and not result["relative_exists"]
    assert {"rlimit-as", "rlimit-cpu", "rlimit-fsize"} <= set(report["layers"])
    if "landlock" in report["layers"]:  # the parent's secrets in /proc are out of reach even after an escape
        assert result["read_parent_environ"] == 13 and result["read_etc"] == 13  # EACCES
    if "seccomp" not in report["layers"]:
        pytest.skip(f"seccomp unavailable here: {report['notes']}")
    eperm = 1
    for name in ("socket", "write_abs", "write_rel", "exec", "fork", "kill_self", "unlink"):
        assert result[name] == eperm, (name, result[name])
    assert children_of_me() == []


def test_memory_limit_in_child(snapshots):
    source = "def compute_reward():\n    x = np.ones((8000, 8000))\n    return np.zeros((x.shape[0] * 0 + 2, 30))\n"
    tight = check_functions(
        None, source, "batched", snapshots[:1], Limits(wall_seconds=5, cpu_seconds=4, memory_mb=400)
    )
    assert isinstance(tight.errors[0], ResourceLimit)  # 512 MB array > 400 MB address space
    assert tight.errors[0].line == 2
    roomy = check_functions(
        None, source, "batched", snapshots[:1], Limits(wall_seconds=5, cpu_seconds=4, memory_mb=2048)
    )
    assert roomy.ok, roomy.errors


def test_no_sandbox_processes_left_behind():
    assert children_of_me() == []
    assert sandbox_processes() == []
