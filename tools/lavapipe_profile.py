#!/usr/bin/python3
"""Where lavapipe spends a command's time, down to the JIT-compiled shader code.

    tools/lavapipe_profile.py [--attach-after S] [--out DIR] -- COMMAND [ARG ...]

Runs COMMAND under `perf record`, attaches gdb once after S seconds (while the shaders of
interest are running) to dump every anonymous executable mapping (llvmpipe's JIT code),
disassembles the dumps with objdump, and bins the samples that fall in them by function
(code between two `ret`) and, inside a function, by its long loops (backward jumps over
more than 1 KiB). For each hot function it prints its share of the JIT samples and its
instruction mix (multiplies, adds, fused multiply-adds, stack moves, blends for masked
writes, calls). The disassembly stays in DIR for reading (jit_*.s, addresses as in the
samples). The mapping only holds the pipelines compiled so far: attach after the first
dispatch of the shader of interest.

Needs perf and gdb (`apt-get install linux-perf gdb`) and permission to use perf events
and ptrace. docs/DECISIONS.md ("What llvmpipe makes of the packed linear") shows what the
output led to.
"""
import argparse
import bisect
import collections
import os
import re
import shutil
import subprocess
import sys
import time

GDB_DUMP = r'''
import gdb
out = open("{out}/maps.txt", "w")
for line in gdb.execute("info proc mappings", to_string=True).splitlines():
    f = line.split()
    # start end size offset perms [file]: anonymous executable mappings have no file
    if len(f) == 5 and f[0].startswith("0x") and "x" in f[4]:
        lo, hi = int(f[0], 16), int(f[1], 16)
        if hi - lo <= (256 << 20):
            gdb.execute("dump binary memory {out}/jit_%x.bin 0x%x 0x%x" % (lo, lo, hi))
            out.write("%x %x\n" % (lo, hi))
out.close()
'''

MIX = [("mul", r"vmulp[sd]"), ("add/sub", r"v(add|sub)p[sd]"), ("fma", r"vfn?m(add|sub)\d+p[sd]"),
       ("stack mov", r"vmov(aps|ups|dqa|dqu)\S*\s.*\(%rsp\)"), ("blend", r"vblendvp[sd]|vpblendvb"),
       ("call", r"call")]


def need(tool, package):
    if not shutil.which(tool):
        sys.exit(f"lavapipe_profile: needs {tool} (apt-get install {package})")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--attach-after", type=float, default=5.0, help="seconds before the gdb dump")
    ap.add_argument("--out", default="lavapipe-profile", help="directory for the dumps")
    ap.add_argument("--top", type=int, default=8, help="functions to report")
    ap.add_argument("command", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    if not cmd:
        ap.error("no COMMAND (give it after --)")
    need("perf", "linux-perf")
    need("gdb", "gdb")
    need("objdump", "binutils")
    os.makedirs(a.out, exist_ok=True)
    for f in os.listdir(a.out):
        if f.startswith("jit_") or f in ("maps.txt", "perf.data"):
            os.remove(os.path.join(a.out, f))
    with open(os.path.join(a.out, "dump.py"), "w") as f:
        f.write(GDB_DUMP.format(out=os.path.abspath(a.out)))

    perf = subprocess.Popen(["perf", "record", "-F", "2999", "-o", os.path.join(a.out, "perf.data"),
                             "--", *cmd], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(a.attach_after)
    child = subprocess.run(["pgrep", "-P", str(perf.pid)], capture_output=True, text=True).stdout.split()
    if perf.poll() is not None or not child:
        perf.wait()
        sys.exit(f"lavapipe_profile: the command ended before the dump at {a.attach_after} s; "
                 "give a smaller --attach-after")
    subprocess.run(["gdb", "-p", child[0], "-batch", "-x", os.path.join(a.out, "dump.py")],
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    err = perf.communicate()[1]
    maps = os.path.join(a.out, "maps.txt")
    if not os.path.exists(maps) or os.path.getsize(maps) == 0:
        sys.exit("lavapipe_profile: gdb dumped no executable anonymous mapping (ptrace allowed? "
                 f"is it a Vulkan program on lavapipe?)\n{err[-2000:]}")
    ips = [int(v, 16) for v in subprocess.run(
        ["perf", "script", "-i", os.path.join(a.out, "perf.data"), "-F", "ip"],
        capture_output=True, text=True).stdout.split()]

    funcs = []  # (start, end, lines of disassembly)
    ranges = [tuple(int(v, 16) for v in line.split()) for line in open(maps)]
    for lo, hi in ranges:
        s_path = os.path.join(a.out, "jit_%x.s" % lo)
        with open(s_path, "w") as f:
            subprocess.run(["objdump", "-D", "-b", "binary", "-m", "i386:x86-64", "--no-show-raw-insn",
                            f"--adjust-vma=0x{lo:x}", os.path.join(a.out, "jit_%x.bin" % lo)],
                           stdout=f, check=True)
        body, start = [], lo
        for ln in open(s_path):
            m = re.match(r"\s+([0-9a-f]+):\s+(.*)", ln)
            if not m:
                continue
            addr, text = int(m.group(1), 16), m.group(2)
            body.append((addr, text))
            if text.startswith("ret"):
                funcs.append((start, addr, body))
                body, start = [], addr + 1
    starts = [f[0] for f in funcs]
    in_jit = [ip for ip in ips if any(lo <= ip < hi for lo, hi in ranges)]
    print(f"{len(ips)} samples, {len(in_jit)} in JIT code ({100 * len(in_jit) / max(1, len(ips)):.0f}%), "
          f"{len(funcs)} functions; disassembly in {a.out}/")
    per = collections.Counter()
    for ip in in_jit:
        k = bisect.bisect_right(starts, ip) - 1
        if k >= 0 and ip <= funcs[k][1]:
            per[k] += 1
    for k, n in per.most_common(a.top):
        lo, hi, body = funcs[k]
        mix = ", ".join(f"{name} {sum(1 for _, t in body if re.match(rx, t))}" for name, rx in MIX)
        print(f"\n{100 * n / len(in_jit):5.1f}%  0x{lo:x}-0x{hi:x}  {len(body)} instructions: {mix}")
        for addr, text in body:
            m = re.match(r"j\S+\s+0x([0-9a-f]+)", text)
            if m and addr - int(m.group(1), 16) > 1024:
                top = int(m.group(1), 16)
                inside = sum(1 for ip in in_jit if top <= ip <= addr)
                print(f"        loop 0x{top:x}-0x{addr:x}: {100 * inside / len(in_jit):.1f}% "
                      f"({sum(1 for x, _ in body if top <= x <= addr)} instructions)")


if __name__ == "__main__":
    main()
