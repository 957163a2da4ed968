#!/usr/bin/python3
"""Checks of deploy/: the Grafana dashboard, and Prometheus scraping a real blurr-server.

  deploy_test.py dashboard  --deploy_dir DIR
      The dashboard JSON's structure: every panel has a title, type, gridPos (inside the 24-column
      grid, no overlaps), the DS_PROMETHEUS datasource and targets with unique refIds and an expr;
      the latency panels draw threshold lines at 0.2 s and 0.333 s; every Grafana variable an expr
      uses is defined; every per-device series is filtered by the `device` variable; the provisioned
      datasource's uid is the dashboard's default. Grafana itself is not a Debian 12 package, so
      this is as far as the JSON can be checked without one.

  deploy_test.py prometheus --deploy_dir DIR --server BLURR_SERVER --cli BLURR_CLI
      `promtool check config` / `check rules` on deploy/prometheus; then a real blurr-server
      (--synthetic pi0-tiny, two CPU engines: --device cpu:0,cpu:1, so every per-device series has
      two `device` values) on free loopback ports, a real Prometheus (/usr/bin/prometheus) running
      deploy/prometheus/prometheus.yml with only the target and the intervals (1 s) changed, traffic
      from blurr-cli (two presets, unary and streaming Acts, and Acts with a bad state so the error
      ratio has data). Every expr of the dashboard (Grafana variables substituted) and every
      recording rule is evaluated through Prometheus's HTTP API: status success, and at least one
      series with a finite value; range queries too. Every metric the dashboard names is one the
      server exports. Exit code 77 (ctest SKIP_RETURN_CODE) when Debian's prometheus package is
      not installed.

Standard library only. Everything listens on 127.0.0.1; children are killed by PID at the end (and
by the kernel, PR_SET_DEATHSIG, if this script dies first).
"""

import argparse
import ctypes
import json
import math
import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.parse
import urllib.request

PROMETHEUS = "/usr/bin/prometheus"
PROMTOOL = "/usr/bin/promtool"
SKIP = 77

DASHBOARD = "grafana/dashboards/blurr-serve.json"
DATASOURCE_PROVISIONING = "grafana/provisioning/datasources/blurr-prometheus.yml"
PROMETHEUS_CONFIG = "prometheus/prometheus.yml"
PROMETHEUS_RULES = "prometheus/rules.yml"
SHIPPED_TARGET = "127.0.0.1:9464"  # the scrape target in prometheus.yml (blurr-server's default)
JOB = "blurr-serve"

# Panels the issue asks for; each must exist, and (like every panel) return data under traffic.
CORE_PANELS = [
    "Act latency p50 by preset",
    "Act latency p99 by preset",
    "Act stage latency p99 by stage",
    "Act/s",
    "Error ratio",
    "GFLOPS",
    "VRAM used and peak",
    "Episodes active",
    "Queue depth",
    "Batch size",
]
BUDGETS_S = (0.2, 0.333)  # threshold lines on every panel in seconds
# The server's engines in the live test, and the series that carry their `device` label.
DEVICES = ["cpu:0", "cpu:1"]
PER_DEVICE_METRICS = {
    "blurr_act_duration_seconds", "blurr_batch_size", "blurr_queue_depth", "blurr_episodes_active",
    "blurr_episode_cache_bytes", "blurr_gpu_memory_used_bytes", "blurr_gpu_memory_peak_bytes",
    "blurr_model_flops_total", "blurr_act_gflops",
}
SELECTOR = re.compile(r"\b(blurr_\w+)\{([^}]*)\}")

# Grafana's built-in variables, as the test evaluates them: scrape interval 1 s, so Grafana's
# $__rate_interval would be 4 s; 15 s keeps the whole few seconds of traffic inside the window.
BUILTINS = {
    "__rate_interval": "15s",
    "__interval": "2s",
    "__interval_ms": "2000",
    "__range": "5m",
    "__range_s": "300",
    "__range_ms": "300000",
}
VARIABLE = re.compile(r"\$\{(\w+)(?::\w+)?\}|\[\[(\w+)(?::\w+)?\]\]|\$(\w+)")


class Failures:
    def __init__(self):
        self.messages = []

    def check(self, ok, message):
        if not ok:
            self.messages.append(message)
            print(f"FAIL: {message}", flush=True)
        return ok


# ---- the dashboard ----

def load_dashboard(deploy_dir):
    with open(os.path.join(deploy_dir, DASHBOARD)) as f:
        return json.load(f)


def all_panels(dashboard):
    """Every panel, including those nested in collapsed rows."""
    for panel in dashboard.get("panels", []):
        yield panel
        yield from panel.get("panels", [])


def template_values(dashboard):
    """Template variable -> the value a query is run with: ".*" for multi/All, else the current value."""
    values = {}
    for var in dashboard.get("templating", {}).get("list", []):
        if var.get("includeAll") or var.get("multi"):
            values[var["name"]] = var.get("allValue") or ".*"
        else:
            values[var["name"]] = str(var.get("current", {}).get("value", ""))
    return values


def substitute(expr, values):
    """expr with Grafana variables replaced; raises KeyError naming an undefined variable."""
    def one(match):
        name = match.group(1) or match.group(2) or match.group(3)
        if name in BUILTINS:
            return BUILTINS[name]
        if name in values:
            return values[name]
        raise KeyError(name)
    return VARIABLE.sub(one, expr)


def variable_query(var):
    query = var.get("query")
    if isinstance(query, dict):
        query = query.get("query", "")
    return query or ""


def check_dashboard(deploy_dir, failures):
    dashboard = load_dashboard(deploy_dir)
    check = failures.check
    check(dashboard.get("title"), "dashboard has no title")
    check(dashboard.get("uid"), "dashboard has no uid")
    check(38 <= dashboard.get("schemaVersion", 0) <= 41,
          f"schemaVersion {dashboard.get('schemaVersion')} (want about 39)")

    variables = {v.get("name"): v for v in dashboard.get("templating", {}).get("list", [])}
    ds_var = variables.get("DS_PROMETHEUS", {})
    check(ds_var.get("type") == "datasource" and ds_var.get("query") == "prometheus",
          "templating has no datasource variable DS_PROMETHEUS of type prometheus")
    with open(os.path.join(deploy_dir, DATASOURCE_PROVISIONING)) as f:
        provisioning = f.read()
    uids = re.findall(r"^\s*uid:\s*(\S+)\s*$", provisioning, re.M)
    default_uid = ds_var.get("current", {}).get("value")
    check(uids == [default_uid], f"provisioned datasource uids {uids}; the dashboard's default is {default_uid!r}")
    check(re.search(r"^\s*type:\s*prometheus\s*$", provisioning, re.M), "provisioned datasource is not prometheus")
    values = template_values(dashboard)
    for name, var in variables.items():
        if var.get("type") == "query":
            check(var.get("datasource", {}).get("uid") == "${DS_PROMETHEUS}",
                  f"variable {name}: datasource is not ${{DS_PROMETHEUS}}")
            try:
                substitute(variable_query(var), values)
            except KeyError as e:
                check(False, f"variable {name}: query uses undefined variable ${e.args[0]}")

    panels = list(all_panels(dashboard))
    titles = [p.get("title") for p in panels]
    for title in CORE_PANELS:
        check(title in titles, f"no panel titled {title!r}")
    ids = [p.get("id") for p in panels]
    check(len(ids) == len(set(ids)) and None not in ids, f"panel ids not unique: {ids}")

    cells = {}
    for panel in panels:
        title = panel.get("title")
        where = f"panel {title!r}"
        check(isinstance(title, str) and title, f"panel id {panel.get('id')} has no title")
        check(panel.get("type") in ("row", "timeseries", "stat", "gauge", "bargauge", "table", "heatmap", "text"),
              f"{where}: type {panel.get('type')!r}")
        grid = panel.get("gridPos", {})
        if not check(all(isinstance(grid.get(k), int) for k in "xywh"), f"{where}: gridPos {grid}"):
            continue
        check(grid["w"] > 0 and grid["h"] > 0 and grid["x"] >= 0 and grid["x"] + grid["w"] <= 24,
              f"{where}: gridPos {grid} outside the 24-column grid")
        covered = [(x, y) for x in range(grid["x"], grid["x"] + grid["w"])
                   for y in range(grid["y"], grid["y"] + grid["h"])]
        overlapped = sorted({cells[c] for c in covered if c in cells})
        check(not overlapped, f"{where} overlaps panels {overlapped}")
        cells.update((c, title) for c in covered)
        if panel.get("type") == "row":
            continue
        check(panel.get("datasource") == {"type": "prometheus", "uid": "${DS_PROMETHEUS}"},
              f"{where}: datasource {panel.get('datasource')}")
        targets = panel.get("targets", [])
        check(targets, f"{where}: no targets")
        ref_ids = [t.get("refId") for t in targets]
        check(all(ref_ids) and len(set(ref_ids)) == len(ref_ids), f"{where}: refIds {ref_ids}")
        for t in targets:
            check(isinstance(t.get("expr"), str) and t["expr"].strip(), f"{where} {t.get('refId')}: no expr")
            check(t.get("datasource", panel.get("datasource")) == panel.get("datasource"),
                  f"{where} {t.get('refId')}: datasource differs from the panel's")
            try:
                substitute(t.get("expr", ""), values)
            except KeyError as e:
                check(False, f"{where} {t.get('refId')}: undefined variable ${e.args[0]}")
            if "rate(" in t.get("expr", ""):
                check("$__rate_interval" in t["expr"], f"{where} {t.get('refId')}: rate without $__rate_interval")
            for name, selector in SELECTOR.findall(t.get("expr", "")):
                if re.sub(r"_(bucket|sum|count)$", "", name) in PER_DEVICE_METRICS:
                    check('device=~"$device"' in selector,
                          f"{where} {t.get('refId')}: {name} is per device but not filtered by $device")

        defaults = panel.get("fieldConfig", {}).get("defaults", {})
        if "latency" in title.lower() or defaults.get("unit") == "s":
            steps = [s.get("value") for s in defaults.get("thresholds", {}).get("steps", [])]
            for budget in BUDGETS_S:
                check(budget in steps, f"{where}: no threshold at {budget} s (steps {steps})")
            mode = defaults.get("custom", {}).get("thresholdsStyle", {}).get("mode")
            check(mode in ("line", "line+area", "dashed", "dashed+area"), f"{where}: thresholdsStyle {mode!r}, not lines")
            check(defaults.get("unit") == "s", f"{where}: unit {defaults.get('unit')!r}, want s")
    return dashboard


# ---- child processes ----

def _die_with_parent():
    # PR_SET_DEATHSIG: the kernel kills the child if this script dies (e.g. ctest's timeout).
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)


class Children:
    def __init__(self):
        self.procs = []

    def start(self, argv, **kwargs):
        proc = subprocess.Popen(argv, preexec_fn=_die_with_parent, **kwargs)
        self.procs.append(proc)
        return proc

    def stop_all(self):
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.terminate()  # SIGTERM to this PID only
        deadline = time.monotonic() + 10
        for proc in reversed(self.procs):
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tail(path, lines=30):
    try:
        with open(path, errors="replace") as f:
            return "".join(f.readlines()[-lines:])
    except OSError:
        return ""


def wait_for(what, deadline_s, poll):
    """Calls poll() until it returns a truthy value; raises TimeoutError after deadline_s."""
    end = time.monotonic() + deadline_s
    while True:
        value = poll()
        if value:
            return value
        if time.monotonic() > end:
            raise TimeoutError(f"timed out after {deadline_s} s waiting for {what}")
        time.sleep(0.25)


# ---- Prometheus's HTTP API ----

class PrometheusApi:
    def __init__(self, address):
        self.base = f"http://{address}"

    def get(self, path, params=()):
        url = self.base + path + ("?" + urllib.parse.urlencode(params) if params else "")
        try:
            with urllib.request.urlopen(url, timeout=10) as r:
                return json.load(r)
        except urllib.error.HTTPError as e:  # 400/422: a parse or evaluation error, with a JSON body
            body = e.read().decode(errors="replace")
            try:
                return json.loads(body)
            except ValueError:
                return {"status": "error", "error": f"HTTP {e.code}: {body}"}

    def ready(self):
        try:
            with urllib.request.urlopen(self.base + "/-/ready", timeout=2) as r:
                return r.status == 200
        except (urllib.error.URLError, OSError):
            return False

    def query(self, expr, at=None):
        params = [("query", expr)] + ([("time", f"{at:.3f}")] if at else [])
        return self.get("/api/v1/query", params)

    def query_range(self, expr, start, end, step):
        return self.get("/api/v1/query_range",
                        [("query", expr), ("start", f"{start:.3f}"), ("end", f"{end:.3f}"), ("step", step)])

    def scalar(self, expr):
        """The single value of expr, or None."""
        r = self.query(expr)
        if r.get("status") != "success" or len(r["data"]["result"]) != 1:
            return None
        return float(r["data"]["result"][0]["value"][1])


def finite_values(data):
    """The finite sample values of an instant or range query's data."""
    if data["resultType"] == "scalar":
        samples = [data["result"]]
    elif data["resultType"] == "vector":
        samples = [s["value"] for s in data["result"]]
    else:
        samples = [v for s in data["result"] for v in s.get("values", [])]
    return [float(v) for _, v in samples if math.isfinite(float(v))]


# ---- the live test ----

def start_server(children, server_bin, workdir):
    log = open(os.path.join(workdir, "server.log"), "w")
    proc = children.start([server_bin, "--synthetic", "pi0-tiny", "--seed", "7", "--device", ",".join(DEVICES),
                           "--listen", "127.0.0.1:0", "--metrics_listen", "127.0.0.1:0", "--drain_timeout", "2s"],
                          stdout=subprocess.PIPE, stderr=log, text=True)
    lines = queue.Queue()

    def read():
        for line in proc.stdout:
            lines.put(line.strip())
    threading.Thread(target=read, daemon=True).start()
    addresses = {}
    end = time.monotonic() + 30
    while len(addresses) < 2:
        if proc.poll() is not None:
            raise RuntimeError(f"blurr-server exited with {proc.returncode}:\n{tail(log.name)}")
        try:
            line = lines.get(timeout=max(0.1, end - time.monotonic()))
        except queue.Empty:
            raise TimeoutError(f"blurr-server printed no addresses in 30 s:\n{tail(log.name)}")
        m = re.fullmatch(r"(listening|metrics) on (127\.0\.0\.1:\d+)", line)
        if m:
            addresses[m.group(1)] = m.group(2)
    return proc, addresses["listening"], addresses["metrics"], log.name


def run_cli(cli, command, server, *flags, timeout=30):
    return subprocess.run([cli, command, "--server", server, *flags], capture_output=True, text=True,
                          timeout=timeout, preexec_fn=_die_with_parent)


def write_prometheus_config(deploy_dir, workdir, metrics_address):
    """deploy/prometheus/prometheus.yml with the target and the intervals changed; rules.yml beside it."""
    with open(os.path.join(deploy_dir, PROMETHEUS_CONFIG)) as f:
        text = f.read()
    text, n = re.subn(r"^(\s*-\s*)" + re.escape(SHIPPED_TARGET) + r"\s*$", r"\g<1>" + metrics_address, text,
                      flags=re.M)
    if n != 1:
        raise ValueError(f"{PROMETHEUS_CONFIG} should list {SHIPPED_TARGET} once as a target, found {n}")
    text, n = re.subn(r"^(\s*(?:scrape|evaluation)_interval:\s*)\S+", r"\g<1>1s", text, flags=re.M)
    text = re.sub(r"^(\s*scrape_timeout:\s*)\S+", r"\g<1>1s", text, flags=re.M)
    if n != 2:
        raise ValueError(f"{PROMETHEUS_CONFIG}: want one scrape_interval and one evaluation_interval, found {n}")
    path = os.path.join(workdir, "prometheus.yml")
    with open(path, "w") as f:
        f.write(text)
    shutil.copy(os.path.join(deploy_dir, PROMETHEUS_RULES), os.path.join(workdir, "rules.yml"))
    return path


def start_prometheus(children, config, workdir):
    for attempt in range(3):
        address = f"127.0.0.1:{free_port()}"
        log_path = os.path.join(workdir, f"prometheus-{attempt}.log")
        proc = children.start([PROMETHEUS, f"--config.file={config}",
                               f"--storage.tsdb.path={os.path.join(workdir, f'tsdb-{attempt}')}",
                               f"--web.listen-address={address}", "--log.level=info"],
                              stdout=subprocess.DEVNULL, stderr=open(log_path, "w"))
        api = PrometheusApi(address)
        try:
            wait_for("Prometheus /-/ready", 20, lambda: proc.poll() is not None or api.ready())
        except TimeoutError:
            raise TimeoutError(f"Prometheus not ready in 20 s:\n{tail(log_path)}")
        if proc.poll() is None:
            return api, log_path
        if "address already in use" not in tail(log_path):  # lost the port race: try another one
            raise RuntimeError(f"prometheus exited with {proc.returncode}:\n{tail(log_path)}")
    raise RuntimeError("prometheus: no free port after 3 tries")


def drive_traffic(cli, server, failures):
    """A few seconds of load on two presets, a streamed episode, and Acts with a bad state."""
    loads = [subprocess.Popen([cli, "load", "--server", server, "--robots", "2", "--seconds", "4", "--json"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_die_with_parent),
             subprocess.Popen([cli, "load", "--server", server, "--robots", "1", "--seconds", "4", "--preset",
                               "blurr", "--json"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_die_with_parent)]
    try:
        stream = run_cli(cli, "run", server, "--acts", "3", "--stream", "--json")
        failures.check(stream.returncode == 0, f"blurr-cli run --stream: exit {stream.returncode}: {stream.stderr}")
        for _ in range(3):  # 2 values where the model wants 8: INVALID_ARGUMENT, for the error ratio
            bad = run_cli(cli, "run", server, "--acts", "1", "--state", "0.5,0.25")
            failures.check(bad.returncode == 1 and "INVALID_ARGUMENT" in bad.stderr,
                           f"blurr-cli run with a bad state: exit {bad.returncode}: {bad.stderr}")
        for load in loads:
            out, err = load.communicate(timeout=30)
            if not failures.check(load.returncode == 0, f"blurr-cli load: exit {load.returncode}: {err}"):
                continue
            report = json.loads(out)
            failures.check(report["acts_ok"] > 0 and report["errors_total"] == 0, f"blurr-cli load: {out}")
            print(f"load: {report['acts_ok']} Acts, {report['acts_per_second']:.0f}/s", flush=True)
    finally:
        for load in loads:
            if load.poll() is None:
                load.kill()
                load.wait()


def check_queries(api, dashboard, metrics_address, failures):
    values = template_values(dashboard)
    now = time.time()
    checked = 0
    for panel in all_panels(dashboard):
        for t in panel.get("targets", []):
            where = f"panel {panel['title']!r} {t['refId']}"
            try:
                expr = substitute(t["expr"], values)
            except KeyError as e:
                failures.check(False, f"{where}: undefined variable ${e.args[0]}")
                continue
            r = api.query(expr, now)
            if not failures.check(r.get("status") == "success", f"{where}: {r.get('errorType')}: {r.get('error')}\n  {expr}"):
                continue
            data = r["data"]
            failures.check(finite_values(data), f"{where}: no data (no finite value) for\n  {expr}\n  {data}")
            rr = api.query_range(expr, now - 30, now, "2s")
            failures.check(rr.get("status") == "success", f"{where}: range query: {rr.get('error')}")
            checked += 1
            print(f"ok {where}: {len(data['result'])} series", flush=True)
    failures.check(checked > 0, "the dashboard has no exprs")

    # Query variables: label_values(SELECTOR, LABEL), as Grafana runs it (the label values API).
    for var in dashboard.get("templating", {}).get("list", []):
        if var.get("type") != "query":
            continue
        m = re.fullmatch(r"\s*label_values\((.+),\s*(\w+)\s*\)\s*", variable_query(var))
        if not failures.check(m, f"variable {var['name']}: query {variable_query(var)!r} is not label_values(...)"):
            continue
        try:
            selector = substitute(m.group(1), values)
        except KeyError as e:
            failures.check(False, f"variable {var['name']}: undefined variable ${e.args[0]}")
            continue
        r = api.get(f"/api/v1/label/{m.group(2)}/values", [("match[]", selector)])
        failures.check(r.get("status") == "success" and r["data"], f"variable {var['name']}: {r}")
        print(f"ok variable {var['name']}: {r.get('data')}", flush=True)
        if var["name"] == "instance":
            failures.check(r.get("data") == [metrics_address], f"variable instance: {r.get('data')}")
        if var["name"] == "job":
            failures.check(r.get("data") == [JOB], f"variable job: {r.get('data')}")
        if var["name"] == "device":
            failures.check(r.get("data") == DEVICES, f"variable device: {r.get('data')}")

    # Every blurr_* metric the dashboard names is exported by the server.
    names = set(api.get("/api/v1/label/__name__/values")["data"])
    exprs = [t["expr"] for p in all_panels(dashboard) for t in p.get("targets", [])]
    exprs += [variable_query(v) for v in dashboard.get("templating", {}).get("list", [])]
    for name in sorted(set(re.findall(r"\bblurr_\w+", " ".join(exprs)))):
        failures.check(name in names, f"the dashboard names {name}, which Prometheus has not scraped")


def check_rules(api, failures):
    groups = api.get("/api/v1/rules")["data"]["groups"]
    rules = [r for g in groups for r in g["rules"] if r["type"] == "recording"]
    failures.check(rules, "Prometheus loaded no recording rules")
    for rule in rules:
        failures.check(rule["health"] == "ok", f"rule {rule['name']}: {rule['health']} {rule.get('lastError')}")
    # The rules evaluate every second; wait for a round that saw the traffic.
    pending = {r["name"] for r in rules}

    def all_have_data():
        for name in list(pending):
            r = api.query(name)
            if r.get("status") == "success" and finite_values(r["data"]):
                pending.discard(name)
                print(f"ok rule {name}: {len(r['data']['result'])} series", flush=True)
        return not pending
    try:
        wait_for("recording rules with data", 10, all_have_data)
    except TimeoutError:
        failures.check(False, f"recording rules without data: {sorted(pending)}")


def live(args, failures):
    if not (os.access(PROMETHEUS, os.X_OK) and os.access(PROMTOOL, os.X_OK)):
        print(f"SKIP: {PROMETHEUS} / {PROMTOOL} not installed (Debian package prometheus; scripts/setup installs it)")
        return SKIP
    for binary in (args.server, args.cli):
        if not os.access(binary, os.X_OK):
            failures.check(False, f"{binary} is not built (ninja -C build blurr-server blurr-cli)")
            return 1
    config = os.path.join(args.deploy_dir, PROMETHEUS_CONFIG)
    for argv in ([PROMTOOL, "check", "config", config],
                 [PROMTOOL, "check", "rules", os.path.join(args.deploy_dir, PROMETHEUS_RULES)]):
        r = subprocess.run(argv, capture_output=True, text=True, timeout=30)
        failures.check(r.returncode == 0, f"{' '.join(argv)}: exit {r.returncode}\n{r.stdout}{r.stderr}")
    dashboard = load_dashboard(args.deploy_dir)

    children = Children()
    workdir = tempfile.mkdtemp(prefix="blurr-deploy-test-")
    logs = []
    try:
        server, grpc_address, metrics_address, server_log = start_server(children, args.server, workdir)
        logs.append(server_log)
        print(f"blurr-server: gRPC {grpc_address}, metrics {metrics_address}", flush=True)

        def serving():
            r = run_cli(args.cli, "info", grpc_address, "--json", "--attempts", "1", "--timeout_ms", "2000")
            return r.returncode == 0 and json.loads(r.stdout).get("serving_status") == "SERVING"
        wait_for("SERVING", 30, serving)

        prom_config = write_prometheus_config(args.deploy_dir, workdir, metrics_address)
        r = subprocess.run([PROMTOOL, "check", "config", prom_config], capture_output=True, text=True, timeout=30)
        failures.check(r.returncode == 0, f"promtool check config (generated): {r.stdout}{r.stderr}")
        api, prom_log = start_prometheus(children, prom_config, workdir)
        logs.append(prom_log)
        print(f"prometheus: {api.base}", flush=True)
        up = f'count_over_time(up{{job="{JOB}", instance="{metrics_address}"}}[1m])'
        wait_for("2 scrapes", 20, lambda: (api.scalar(up) or 0) >= 2)
        failures.check(api.scalar(f'up{{job="{JOB}"}}') == 1, "up != 1")

        drive_traffic(args.cli, grpc_address, failures)
        traffic_end = time.time()
        # Two scrapes after the traffic, so the last counters are in Prometheus.
        wait_for("a scrape after the traffic", 10,
                 lambda: (api.scalar(f'timestamp(up{{job="{JOB}"}})') or 0) > traffic_end + 1)
        failures.check((api.scalar(f'max(max_over_time(blurr_episodes_active{{job="{JOB}"}}[1m]))') or 0) >= 1,
                       "Prometheus never saw an active episode during the load")
        # The robots' episodes were spread over both engines (at least one on each at some point).
        per_device = f'count(max_over_time(blurr_episodes_active{{job="{JOB}"}}[1m]) >= 1)'
        failures.check(api.scalar(per_device) == len(DEVICES),
                       f"episodes were not placed on every device: {api.query(per_device).get('data')}")

        check_queries(api, dashboard, metrics_address, failures)
        check_rules(api, failures)
    except (TimeoutError, RuntimeError, ValueError, subprocess.TimeoutExpired) as e:
        failures.check(False, str(e))
    finally:
        children.stop_all()
        if failures.messages:
            for log in logs:
                print(f"---- {os.path.basename(log)} (tail)\n{tail(log)}")
        shutil.rmtree(workdir, ignore_errors=True)
    return 1 if failures.messages else 0


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", choices=["dashboard", "prometheus"])
    parser.add_argument("--deploy_dir", required=True)
    parser.add_argument("--server", help="blurr-server binary (prometheus mode)")
    parser.add_argument("--cli", help="blurr-cli binary (prometheus mode)")
    args = parser.parse_args()
    failures = Failures()
    start = time.monotonic()
    if args.mode == "dashboard":
        check_dashboard(args.deploy_dir, failures)
        code = 1 if failures.messages else 0
    else:
        if not args.server or not args.cli:
            parser.error("prometheus mode needs --server and --cli")
        code = live(args, failures)
    summary = {0: "PASS", SKIP: "SKIP"}.get(code, f"FAIL ({len(failures.messages)} failures)")
    print(f"{args.mode}: {summary} in {time.monotonic() - start:.1f} s")
    return code


if __name__ == "__main__":
    sys.exit(main())
