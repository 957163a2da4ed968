#!/usr/bin/env python3
"""Where an Act's GPU time goes, kernel by kernel: a table from an Nsight Compute CSV.

gpu-check's ncu-act step profiles every kernel of one Act (blurr-bench --acts 1 --warmup 0
--graphs off) for one metric, gpu__time_duration.sum, each kernel serialized with caches
flushed (as an Act's weights come from HBM), and writes the CSV with `ncu --csv --log-file`.
This script groups the launches by kernel function and grid and prints, sorted by total time:

  share  total us  launches  mean us  grid x block  kernel

then the same totals by kernel function alone. The sum is the Act's kernel time without the
launch gaps and overlap a CUDA graph gives (the bench's median is the other number to read).

  ncu_kernel_table.py ncu.csv [--acts N] [--top 40]
  ncu_kernel_table.py --self-test
"""
import argparse
import collections
import csv
import io
import re
import sys

METRIC = "gpu__time_duration.sum"
UNIT_TO_US = {"nsecond": 1e-3, "ns": 1e-3, "usecond": 1.0, "us": 1.0, "msecond": 1e3, "ms": 1e3, "second": 1e6,
              "s": 1e6}


def _number(text):
    return float(text.replace(",", ""))


def _short_name(name):
    """The kernel's function name: template arguments, parameters and return type dropped."""
    depth = 0
    out = []
    for ch in name:
        if ch in "<(":
            depth += 1
        elif ch in ">)":
            depth = max(0, depth - 1)
        elif depth == 0:
            out.append(ch)
    base = "".join(out).strip()
    base = base.split()[-1] if base.split() else name
    return base.split("::")[-1] or name


def parse(text):
    """Launches as (kernel name, grid, block, microseconds) from ncu's CSV (details or raw page)."""
    lines = [line for line in text.splitlines() if line.startswith('"')]
    rows = list(csv.reader(io.StringIO("\n".join(lines))))
    if not rows:
        return []
    header = rows[0]
    col = {name: i for i, name in enumerate(header)}
    launches = []
    if "Metric Name" in col:  # details page: one row per metric per launch
        for row in rows[1:]:
            if len(row) != len(header) or row[col["Metric Name"]] != METRIC:
                continue
            scale = UNIT_TO_US.get(row[col["Metric Unit"]].strip(), None)
            if scale is None:
                raise ValueError("unknown unit %r of %s" % (row[col["Metric Unit"]], METRIC))
            launches.append((row[col["Kernel Name"]], row[col["Grid Size"]], row[col["Block Size"]],
                             _number(row[col["Metric Value"]]) * scale))
    elif METRIC in col:  # raw page: a units row after the header
        units = rows[1]
        scale = UNIT_TO_US.get(units[col[METRIC]].strip(), None)
        if scale is None:
            raise ValueError("unknown unit %r of %s" % (units[col[METRIC]], METRIC))
        for row in rows[2:]:
            if len(row) != len(header):
                continue
            launches.append((row[col["Kernel Name"]], row[col["Grid Size"]], row[col["Block Size"]],
                             _number(row[col[METRIC]]) * scale))
    else:
        raise ValueError("the CSV has no %s column or rows" % METRIC)
    return launches


def table(launches, acts=1, top=40):
    """The report as a list of lines."""
    if not launches:
        return ["no kernel launches in the CSV"]
    total = sum(us for _, _, _, us in launches)
    by_shape = collections.defaultdict(lambda: [0, 0.0])
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for name, grid, block, us in launches:
        short = _short_name(name)
        entry = by_shape[(short, grid, block)]
        entry[0] += 1
        entry[1] += us
        entry = by_name[short]
        entry[0] += 1
        entry[1] += us
    out = ["%d launches, %.1f us of kernel time per Act (%d Act(s) profiled)" % (len(launches) // acts,
                                                                                    total / acts, acts)]
    out.append("%6s %10s %9s %8s  %-28s %s" % ("share", "us/Act", "per Act", "mean us", "grid x block", "kernel"))
    for (short, grid, block), (count, us) in sorted(by_shape.items(), key=lambda kv: -kv[1][1])[:top]:
        shape = "%sx%s" % (re.sub(r"[() ]", "", grid), re.sub(r"[() ]", "", block))
        out.append("%5.1f%% %10.1f %9.1f %8.2f  %-28s %s" % (100.0 * us / total, us / acts, count / acts, us / count,
                                                            shape, short))
    out.append("by kernel function:")
    for short, (count, us) in sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]:
        out.append("%5.1f%% %10.1f %9.1f %8.2f  %s" % (100.0 * us / total, us / acts, count / acts, us / count, short))
    return out


_SAMPLE = '''==PROF== Connected to process 1
"ID","Process ID","Process Name","Host Name","Kernel Name","Context","Stream","Block Size","Grid Size","Device","CC","Section Name","Metric Name","Metric Unit","Metric Value"
"0","1","blurr-bench","h","void blurr::gpu::(anonymous namespace)::RmsNormKernel<__nv_bfloat16>(const T1 *, int)","1","7","(256, 1, 1)","(51, 1, 1)","0","9.0","Command line profiler metrics","gpu__time_duration.sum","usecond","3.10"
"1","1","blurr-bench","h","sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize64x64x64_warpgroupsize1x1x1_execute_segment_k_off_kernel__5x_cublas","1","7","(384, 1, 1)","(40, 1, 1)","0","9.0","Command line profiler metrics","gpu__time_duration.sum","nsecond","6,430"
"2","1","blurr-bench","h","void blurr::gpu::(anonymous namespace)::RmsNormKernel<__nv_bfloat16>(const T1 *, int)","1","7","(256, 1, 1)","(51, 1, 1)","0","9.0","Command line profiler metrics","gpu__time_duration.sum","usecond","2.90"
"2","1","blurr-bench","h","void blurr::gpu::(anonymous namespace)::RmsNormKernel<__nv_bfloat16>(const T1 *, int)","1","7","(256, 1, 1)","(51, 1, 1)","0","9.0","GPU Speed Of Light Throughput","DRAM Throughput","%","1.5"
'''


def self_test():
    launches = parse(_SAMPLE)
    assert len(launches) == 3, launches
    assert abs(launches[1][3] - 6.43) < 1e-9, launches[1]
    assert _short_name(launches[0][0]) == "RmsNormKernel", _short_name(launches[0][0])
    lines = table(launches, acts=1)
    assert lines[0].startswith("3 launches, 12.4 us"), lines[0]
    assert "sm90_xmma_gemm" in lines[2] and "40,1,1x384,1,1" in lines[2], lines[2]  # the largest first
    assert lines[3].split()[2] == "2.0" and "RmsNormKernel" in lines[3], lines[3]
    raw = ('"ID","Kernel Name","Block Size","Grid Size","gpu__time_duration.sum"\n'
           '"","","","","msecond"\n"0","K<int>(int)","(1, 1, 1)","(2, 1, 1)","0.002"\n')
    assert parse(raw) == [("K<int>(int)", "(2, 1, 1)", "(1, 1, 1)", 2.0)], parse(raw)
    try:
        parse('"ID","Kernel Name"\n"0","K"\n')
    except ValueError:
        pass
    else:
        raise AssertionError("a CSV without the metric must be refused")
    print("ncu_kernel_table self-test: ok")


def main(argv):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv", nargs="?", help="ncu --csv --log-file output")
    parser.add_argument("--acts", type=int, default=1, help="Acts (or batch passes) the profile holds")
    parser.add_argument("--top", type=int, default=40, help="rows of each table")
    parser.add_argument("--self-test", action="store_true", help="check the parser on a built-in sample")
    args = parser.parse_args(argv)
    if args.self_test:
        self_test()
        return 0
    if not args.csv or args.acts < 1:
        parser.error("a CSV file and --acts >= 1")
    with open(args.csv, encoding="utf-8", errors="replace") as f:
        launches = parse(f.read())
    print("\n".join(table(launches, args.acts, args.top)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
