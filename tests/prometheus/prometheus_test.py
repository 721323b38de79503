#!/usr/bin/env python3
"""A real Prometheus (Debian's package) on loopback scraping a real srdh-server, with the
project's rules (deploy/prometheus/srdh-rules.yml) loaded. After traffic and a rebuild, every
PromQL query of the Grafana dashboard (deploy/grafana/srdh.json) returns series; the rules
load and pass `promtool check`; the metrics follow Prometheus' naming conventions and keep
their label cardinality bounded. Run by ctest with .venv's python (the srdh package)."""
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
import unittest
import urllib.parse
import urllib.request

import numpy as np
import srdh

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "tests"))
from fixtures.server import ServerProcess  # noqa: E402

SERVER = os.environ["SRDH_SERVER_BIN"]
TOOL = os.environ["SRDH_TOOL"]
ROOM = os.path.join(os.environ["SRDH_BUNDLED_SCENES"], "room")
RULES = os.path.join(ROOT, "deploy/prometheus/srdh-rules.yml")
DASHBOARD = os.path.join(ROOT, "deploy/grafana/srdh.json")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PrometheusScrapesSrdh(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory(prefix="srdh-prom-")
        d = cls.tmp.name
        cls.server = ServerProcess(["--auto-rebuild", "false", "--sample-traffic", "0.5"], directory=d, bin=SERVER, http=True)
        cls.http_port = cls.server.http_port
        cls.client = srdh.Client(cls.server.address)
        cls.scene = cls.client.upload(ROOM)
        subprocess.run([TOOL, "-q", "rays", ROOM, "--view", os.path.join(ROOM, "view.json"), "--res", "48", "--out",
                        os.path.join(d, "view.rays")], check=True)
        cls.rays = np.fromfile(os.path.join(d, "view.rays"), dtype=np.float32).reshape(-1, 8)
        cls.client.submit_rays(cls.scene, cls.rays[::7])
        cls.client.rebuild(cls.scene, wait=True)
        cls.traffic()
        # Prometheus: scrape every second, evaluate the rules every second.
        cls.prom_port = free_port()
        config = os.path.join(d, "prometheus.yml")
        with open(config, "w") as f:
            f.write(f"""global:
  scrape_interval: 1s
  evaluation_interval: 1s
rule_files: ["{RULES}"]
scrape_configs:
  - job_name: srdh
    static_configs:
      - targets: ["127.0.0.1:{cls.http_port}"]
""")
        cls.config = config
        cls.prom_log = open(os.path.join(d, "prometheus.log"), "w")
        cls.prom = subprocess.Popen(
            ["prometheus", f"--config.file={config}", f"--storage.tsdb.path={os.path.join(d, 'tsdb')}",
             f"--web.listen-address=127.0.0.1:{cls.prom_port}"], stderr=cls.prom_log, stdout=cls.prom_log)
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                r = cls.query('up{job="srdh"}')
                if r and r[0]["value"][1] == "1":
                    break
            except OSError:
                pass
            time.sleep(0.5)
        else:
            raise RuntimeError("Prometheus never scraped srdh-server (see prometheus.log)")
        # Traffic while Prometheus scrapes, so that rates have two samples or more.
        for _ in range(8):
            cls.traffic()
            time.sleep(1)

    @classmethod
    def traffic(cls):
        for tree in ("sah", "embree", "auto", "srdh"):
            cls.client.occluded(cls.scene, cls.rays[:200], tree=tree)
            cls.client.occluded(cls.scene, cls.rays, tree=tree)
        cls.client.occluded(cls.scene, cls.rays, tree="sah", layout="binary", want_steps=True)

    @classmethod
    def tearDownClass(cls):
        prom = getattr(cls, "prom", None)
        if prom:
            prom.terminate()
            prom.wait(timeout=30)
        cls.server.stop()
        cls.tmp.cleanup()

    @classmethod
    def query(cls, expr):
        url = f"http://127.0.0.1:{cls.prom_port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
        with urllib.request.urlopen(url, timeout=10) as r:
            body = json.load(r)
        if body["status"] != "success":
            raise AssertionError(f"{expr}: {body}")
        return body["data"]["result"]

    def test_every_dashboard_query_returns_series(self):
        with open(DASHBOARD) as f:
            dash = json.load(f)
        exprs = [t["expr"] for p in dash["panels"] for t in p["targets"]]
        self.assertGreaterEqual(len(exprs), 10)
        for expr in exprs:
            concrete = expr.replace("$scene", ".*").replace("$__range", "5m")
            deadline, result = time.time() + 30, []
            while time.time() < deadline:
                result = self.query(concrete)
                if result:
                    break
                time.sleep(1)
            self.assertTrue(result, f"no series for the dashboard's {expr!r}")
            for series in result:
                if "scene" in series["metric"]:
                    self.assertEqual(series["metric"]["scene"], self.scene, expr)
        # The panels' figures agree with GetStats: rays answered by the SAH tree.
        stats = self.client.stats(self.scene).scenes[0]
        sah_rays = sum(t.rays for t in stats.trees if t.tree == "sah")
        got = self.query(f'srdh_rays_total{{scene="{self.scene}", tree="sah"}}')
        self.assertAlmostEqual(float(got[0]["value"][1]), sah_rays, delta=sah_rays * 0.5)  # scraped a moment apart
        self.assertTrue(self.query(f'srdh_auto_tree{{scene="{self.scene}", tree="{stats.auto_tree}"}} == 1'))
        # One measured kind (tree and layout) answers TREE_AUTO: GetStats' auto_tree and auto_layout.
        answering = self.query(f'srdh_auto_layout{{scene="{self.scene}"}} == 1')
        self.assertEqual(len(answering), 1, answering)
        self.assertEqual(answering[0]["metric"]["tree"], stats.auto_tree)
        self.assertEqual(answering[0]["metric"].get("layout", ""), stats.auto_layout)
        self.assertEqual(len(self.query(f'srdh_auto_layout{{scene="{self.scene}"}}')), len(stats.timings))
        # Embree has no step count: no series, rather than a 0.
        self.assertEqual(self.query('srdh_traversal_steps_total{tree="embree"}'), [])

    def test_rules_load_and_check(self):
        subprocess.run(["promtool", "check", "rules", RULES], check=True, capture_output=True)
        subprocess.run(["promtool", "check", "config", self.config], check=True, capture_output=True)
        with urllib.request.urlopen(f"http://127.0.0.1:{self.prom_port}/api/v1/rules", timeout=10) as r:
            groups = json.load(r)["data"]["groups"]
        rules = [rule for g in groups for rule in g["rules"]]
        self.assertEqual(len(rules), 8)
        for rule in rules:
            self.assertEqual(rule["health"], "ok", rule)
        recorded = {rule["name"] for rule in rules if rule["type"] == "recording"}
        with open(DASHBOARD) as f:
            used = set(re.findall(r"srdh:[a-z0-9_:]+", f.read()))
        self.assertTrue(used, "the dashboard uses the recording rules")
        self.assertLessEqual(used, recorded, "every recording rule the dashboard uses is defined")

    def test_metric_names_and_cardinality(self):
        with urllib.request.urlopen(f"http://127.0.0.1:{self.http_port}/metrics", timeout=10) as r:
            text = r.read().decode()
        types = dict(re.findall(r"^# TYPE (\S+) (\S+)$", text, re.M))
        self.assertGreaterEqual(len(types), 15)
        for name, kind in types.items():
            self.assertTrue(name.startswith("srdh_"), name)
            if kind == "counter":
                self.assertTrue(name.endswith("_total"), f"counter {name} ends in _total")
            else:
                self.assertFalse(name.endswith("_total"), f"{kind} {name} does not end in _total")
            self.assertNotRegex(name, r"_ms$|_millis", f"{name}: base units (seconds)")
        series = [line for line in text.splitlines() if line and not line.startswith("#")]
        self.assertNotIn('version="', text, "no label per tree version: it grows with every rebuild")
        labels = {k for line in series for k in re.findall(r'(\w+)="', line)}
        self.assertLessEqual(labels, {"scene", "tree", "phase", "quantile", "batch_rays", "layout", "path"})  # path: call or doorbell
        self.assertLess(len(series), 200, "series per scene stay bounded")


if __name__ == "__main__":
    unittest.main(verbosity=2)
