"""The child's OS layers: rlimits, a Landlock ruleset and a seccomp-bpf filter, installed with ctypes.

Hand-written because no maintained library installs seccomp or Landlock filters from pure Python. Both are
optional: when one cannot be installed it is left out of the reported layers and the reason is noted. Only
the sandboxed child calls :func:`harden`; the parent never imports this module on the training path.
"""

from __future__ import annotations

import ctypes
import math
import os
import platform
import signal
import struct
import sys
from pathlib import Path

#: the directory holding the ``lamarl`` package: the child puts it on its path and may read beneath it
SRC_ROOT = str(Path(__file__).resolve().parents[3])

_SECCOMP_RET_ALLOW = 0x7FFF0000
_SECCOMP_RET_KILL_PROCESS = 0x80000000
_SECCOMP_RET_ERRNO = 0x00050000
_EPERM, _ENOSYS = 1, 38
_CLONE_THREAD = 0x00010000
_OPEN_WRITE_FLAGS = 0o1 | 0o2 | 0o100 | 0o1000 | 0o2000  # O_WRONLY O_RDWR O_CREAT O_TRUNC O_APPEND
_COMMON_NEW = [424, 425, 426, 427, 428, 429, 430, 431, 432, 433, 434, 438, 440, 442, 447, 452]
_SECCOMP_TABLES = {
    # arch: (AUDIT_ARCH, denied with EPERM, clone, open (flags: arg 1) or None, openat (flags: arg 2), prlimit64)
    "x86_64": (
        0xC000003E,
        [
            29,
            30,
            31,
            41,
            42,
            43,
            44,
            46,
            49,
            50,
            53,
            57,
            58,
            59,
            62,
            64,
            65,
            66,
            67,
            68,
            69,
            70,
            71,
            76,
            77,
            82,
            83,
            84,
            85,
            86,
            87,
            88,
            90,
            91,
            92,
            93,
            94,
            101,
            129,
            132,
            133,
            155,
            160,
            161,
            163,
            165,
            166,
            167,
            168,
            169,
            170,
            171,
            172,
            173,
            175,
            176,
            179,
            188,
            189,
            190,
            197,
            198,
            199,
            200,
            220,
            234,
            235,
            240,
            241,
            242,
            243,
            244,
            245,
            246,
            248,
            249,
            250,
            258,
            259,
            260,
            261,
            263,
            264,
            265,
            266,
            268,
            272,
            280,
            288,
            297,
            298,
            300,
            303,
            304,
            308,
            310,
            311,
            312,
            313,
            316,
            317,
            319,
            320,
            321,
            322,
            323,
        ]
        + _COMMON_NEW,
        56,
        2,
        257,
        302,
    ),
    "aarch64": (
        0xC00000B7,
        [
            5,
            6,
            7,
            14,
            15,
            16,
            33,
            34,
            35,
            36,
            37,
            38,
            39,
            40,
            41,
            45,
            46,
            51,
            52,
            53,
            54,
            55,
            60,
            88,
            89,
            97,
            104,
            105,
            106,
            117,
            129,
            130,
            131,
            138,
            142,
            161,
            162,
            164,
            180,
            181,
            182,
            183,
            184,
            185,
            186,
            187,
            188,
            189,
            190,
            191,
            192,
            193,
            194,
            195,
            196,
            197,
            198,
            199,
            200,
            201,
            202,
            203,
            206,
            211,
            217,
            218,
            219,
            221,
            224,
            225,
            240,
            241,
            242,
            262,
            264,
            265,
            268,
            270,
            271,
            272,
            273,
            276,
            277,
            279,
            280,
            281,
            282,
        ]
        + _COMMON_NEW,
        220,
        None,
        56,
        261,
    ),
}
_SECCOMP_SYSCALL = {"x86_64": 317, "aarch64": 277}


def _bpf_program(arch: str) -> list[tuple[int, int, int, int]]:
    """The classic-BPF filter for ``arch`` as ``(code, jt, jf, k)``: kill a foreign architecture, ``EPERM`` for
    the denied calls, ``ENOSYS`` for clone3/openat2, checked flags for clone/open/openat/prlimit64, allow the rest."""
    audit_arch, denied, nr_clone, nr_open, nr_openat, nr_prlimit = _SECCOMP_TABLES[arch]
    LD, JEQ, JGE, JSET, RET = 0x20, 0x15, 0x35, 0x45, 0x06
    eperm, enosys = _SECCOMP_RET_ERRNO | _EPERM, _SECCOMP_RET_ERRNO | _ENOSYS
    prog = [(LD, 0, 0, 4), (JEQ, 1, 0, audit_arch), (RET, 0, 0, _SECCOMP_RET_KILL_PROCESS), (LD, 0, 0, 0)]
    if arch == "x86_64":
        prog += [(JGE, 0, 1, 0x40000000), (RET, 0, 0, eperm)]  # the x32 ABI
    for nr in sorted(set(denied)):
        prog += [(JEQ, 0, 1, nr), (RET, 0, 0, eperm)]
    for nr in (435, 437):  # clone3, openat2: ENOSYS so that libc falls back to the filtered clone/openat
        prog += [(JEQ, 0, 1, nr), (RET, 0, 0, enosys)]
    # clone: threads only
    prog += [
        (JEQ, 0, 4, nr_clone),
        (LD, 0, 0, 16),
        (JSET, 0, 1, _CLONE_THREAD),
        (RET, 0, 0, _SECCOMP_RET_ALLOW),
        (RET, 0, 0, eperm),
    ]
    # open/openat: read-only
    for nr, flags_offset in ((nr_open, 24), (nr_openat, 32)):
        if nr is not None:
            prog += [
                (JEQ, 0, 4, nr),
                (LD, 0, 0, flags_offset),
                (JSET, 0, 1, _OPEN_WRITE_FLAGS),
                (RET, 0, 0, eperm),
                (RET, 0, 0, _SECCOMP_RET_ALLOW),
            ]
    # prlimit64: queries only (new_limit pointer, arg 2, must be NULL)
    prog += [
        (JEQ, 0, 6, nr_prlimit),
        (LD, 0, 0, 32),
        (JEQ, 0, 3, 0),
        (LD, 0, 0, 36),
        (JEQ, 0, 1, 0),
        (RET, 0, 0, _SECCOMP_RET_ALLOW),
        (RET, 0, 0, eperm),
    ]
    prog.append((RET, 0, 0, _SECCOMP_RET_ALLOW))
    return prog


def _install_seccomp() -> str | None:
    """Install the filter on every thread of this process; returns None on success or why it failed."""
    arch = platform.machine()
    if sys.platform != "linux" or arch not in _SECCOMP_TABLES:
        return f"seccomp unsupported on {sys.platform}/{arch}"

    class SockFilter(ctypes.Structure):
        _fields_ = [("code", ctypes.c_ushort), ("jt", ctypes.c_ubyte), ("jf", ctypes.c_ubyte), ("k", ctypes.c_uint)]

    class SockFprog(ctypes.Structure):
        _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.POINTER(SockFilter))]

    insns = _bpf_program(arch)
    array = (SockFilter * len(insns))(*[SockFilter(*i) for i in insns])
    prog = SockFprog(len(insns), array)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
        libc.syscall.restype = ctypes.c_long
        if libc.prctl(38, 1, 0, 0, 0) != 0:  # PR_SET_NO_NEW_PRIVS
            return f"prctl(PR_SET_NO_NEW_PRIVS) failed: errno {ctypes.get_errno()}"
        # seccomp(SECCOMP_SET_MODE_FILTER, SECCOMP_FILTER_FLAG_TSYNC, &prog); prctl fallback filters one thread
        rc = libc.syscall(
            ctypes.c_long(_SECCOMP_SYSCALL[arch]), ctypes.c_ulong(1), ctypes.c_ulong(1), ctypes.byref(prog)
        )
        if rc != 0:
            rc = libc.prctl(22, 2, ctypes.cast(ctypes.pointer(prog), ctypes.c_void_p).value, 0, 0)
            if rc != 0:
                return f"prctl(PR_SET_SECCOMP) failed: errno {ctypes.get_errno()}"
    except (OSError, AttributeError) as e:
        return f"seccomp unavailable: {e}"
    return None


# Landlock (Linux >= 5.13): after start-up the child may read only the interpreter's own files (stdlib,
# site-packages, the package source) for numpy's lazy imports -- not /proc/<parent>/environ or mem, not
# the user's home, not /etc -- and may create, write or remove nothing.
_LANDLOCK_SYSCALLS = {"x86_64": (444, 445, 446), "aarch64": (444, 445, 446)}
_LANDLOCK_FS_READ = (1 << 2) | (1 << 3)  # READ_FILE | READ_DIR
_LANDLOCK_FS_BITS_BY_ABI = {1: 13, 2: 14, 3: 15, 4: 15, 5: 16}  # number of handled access bits per ABI


def _install_landlock(read_roots: list[str]) -> str | None:
    """Restrict file-system access to reading beneath ``read_roots``; None on success or why it failed."""
    arch = platform.machine()
    if sys.platform != "linux" or arch not in _LANDLOCK_SYSCALLS:
        return f"landlock unsupported on {sys.platform}/{arch}"
    nr_create, nr_add, nr_restrict = _LANDLOCK_SYSCALLS[arch]
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.syscall.restype = ctypes.c_long
        abi = libc.syscall(ctypes.c_long(nr_create), None, ctypes.c_size_t(0), ctypes.c_uint(1))  # ..._VERSION
        if abi < 1:
            return f"landlock unavailable: errno {ctypes.get_errno()}"
        handled = (1 << _LANDLOCK_FS_BITS_BY_ABI.get(abi, 16)) - 1
        attr = struct.pack("<Q", handled)  # struct landlock_ruleset_attr: handled_access_fs only
        ruleset = libc.syscall(
            ctypes.c_long(nr_create), ctypes.c_char_p(attr), ctypes.c_size_t(len(attr)), ctypes.c_uint(0)
        )
        if ruleset < 0:
            return f"landlock_create_ruleset failed: errno {ctypes.get_errno()}"
        try:
            for root in read_roots:
                try:
                    fd = os.open(root, os.O_PATH | os.O_CLOEXEC)
                except OSError:
                    continue
                try:
                    access = _LANDLOCK_FS_READ if os.path.isdir(root) else (1 << 2)
                    rule = struct.pack("<Qi", access, fd)  # struct landlock_path_beneath_attr (packed)
                    if (
                        libc.syscall(
                            ctypes.c_long(nr_add),
                            ctypes.c_int(ruleset),
                            ctypes.c_int(1),
                            ctypes.c_char_p(rule),
                            ctypes.c_uint(0),
                        )
                        != 0
                    ):
                        return f"landlock_add_rule({root}) failed: errno {ctypes.get_errno()}"
                finally:
                    os.close(fd)
            if libc.prctl(38, 1, 0, 0, 0) != 0:  # PR_SET_NO_NEW_PRIVS
                return f"prctl(PR_SET_NO_NEW_PRIVS) failed: errno {ctypes.get_errno()}"
            if libc.syscall(ctypes.c_long(nr_restrict), ctypes.c_int(ruleset), ctypes.c_uint(0)) != 0:
                return f"landlock_restrict_self failed: errno {ctypes.get_errno()}"
        finally:
            os.close(ruleset)
    except (OSError, AttributeError) as e:
        return f"landlock unavailable: {e}"
    return None


def _interpreter_read_roots() -> list[str]:
    roots = {sys.prefix, sys.base_prefix, sys.exec_prefix, sys.base_exec_prefix, SRC_ROOT}
    roots.update(p for p in sys.path if p and os.path.isdir(p))
    return sorted(roots)


def harden(limits: dict, seccomp: bool = True) -> tuple[list[str], list[str], int]:
    """Child side: rlimits, fds, landlock, seccomp. Returns (layers, notes, output fd)."""
    import resource

    layers, notes = [], []
    mem = int(limits["memory_mb"]) * 2**20
    cpu = max(1, math.ceil(limits["cpu_seconds"]))
    for layer, res, value in (
        ("rlimit-as", resource.RLIMIT_AS, (mem, mem)),
        ("rlimit-cpu", resource.RLIMIT_CPU, (cpu, cpu + 1)),
        ("rlimit-fsize", resource.RLIMIT_FSIZE, (0, 0)),
        ("rlimit-core", resource.RLIMIT_CORE, (0, 0)),
    ):
        try:
            resource.setrlimit(res, value)
            layers.append(layer)
        except (ValueError, OSError) as e:
            notes.append(f"{layer} unavailable: {e}")
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes fail with EFBIG instead of killing us
    out_fd = os.dup(1)
    devnull = os.open(os.devnull, os.O_RDWR)
    os.dup2(devnull, 0)
    os.dup2(devnull, 1)
    why = _install_landlock(_interpreter_read_roots())
    if why is None:
        layers.append("landlock")
    else:
        notes.append(why)
    why = _install_seccomp() if seccomp else "seccomp disabled by the caller"
    if why is None:
        layers.append("seccomp")
    else:
        notes.append(why)
    return layers, notes, out_fd
