#!/usr/bin/env python3
"""deploy/: the Kubernetes manifests render with `kubectl kustomize` (base and overlay), validate
offline against the Kubernetes schemas (kubernetes-validate, strict), and carry what a cluster
needs (probes, limits, non-root, secrets mounted where the server's flags read them, a headless
Service, a NetworkPolicy, scrape annotations); the Dockerfile builds with the same scripts as
the test command and runs as a non-root user, health-checked by grpc-health-probe. No engine
runs containers or clusters on these machines: the checks stop at what can be checked offline.
Run by ctest with .venv's python."""
import os
import re
import shutil
import subprocess
import unittest

import kubernetes_validate
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
K8S = os.path.join(ROOT, "deploy/k8s")
KUBE_VERSION = "1.30.0"


def kustomize(path):
    local = os.path.join(ROOT, ".tools/kustomize")  # deploy/install-go-tools.sh, where kubectl is missing
    if shutil.which("kubectl"):
        cmd = ["kubectl", "kustomize", path]
    elif os.path.exists(local) or shutil.which("kustomize"):
        cmd = [local if os.path.exists(local) else "kustomize", "build", path]
    else:
        raise unittest.SkipTest("kubectl missing: kubectl kustomize renders the manifests")
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return [d for d in yaml.safe_load_all(out) if d]


class Manifests(unittest.TestCase):
    def check(self, docs):
        for d in docs:
            kubernetes_validate.validate(d, KUBE_VERSION, strict=True)  # raises on a schema error
        return {d["kind"]: d for d in docs}

    def test_base(self):
        kinds = self.check(kustomize(os.path.join(K8S, "base")))
        self.assertEqual(set(kinds), {"StatefulSet", "Service", "PodDisruptionBudget", "NetworkPolicy", "PersistentVolumeClaim"})
        sts = kinds["StatefulSet"]
        labels = sts["spec"]["template"]["metadata"]["labels"]
        for kind in ("Service", "PodDisruptionBudget", "NetworkPolicy"):
            spec = kinds[kind]["spec"]
            selector = spec.get("selector") if kind == "Service" else (spec.get("selector") or spec.get("podSelector"))["matchLabels"]
            self.assertTrue(selector, f"{kind} selects the pods")
            self.assertLessEqual(selector.items(), labels.items(), f"{kind}'s selector matches the pods' labels")
        self.assertEqual(kinds["Service"]["spec"]["clusterIP"], "None", "headless, for client-side balancing")
        pod = sts["spec"]["template"]["spec"]
        self.assertTrue(pod["securityContext"]["runAsNonRoot"])
        c = pod["containers"][0]
        for probe in ("readinessProbe", "livenessProbe"):
            self.assertIn("grpc-health-probe", c[probe]["exec"]["command"], probe)
        self.assertIn("limits", c["resources"])
        self.assertIn("requests", c["resources"])
        # The Secrets are mounted where the server's flags read them.
        mounts = {m["name"]: m["mountPath"] for m in c["volumeMounts"]}
        args = " ".join(c["args"])
        for flag, volume, key in (("--tls-cert", "tls", "tls.crt"), ("--tls-key", "tls", "tls.key"),
                                  ("--auth-tokens", "tokens", "tokens")):
            self.assertIn(f"{flag}={mounts[volume]}/{key}", args, flag)
        self.assertIn(f"--data-dir={mounts['data']}", args)
        secrets = {v["name"]: v["secret"]["secretName"] for v in pod["volumes"] if "secret" in v}
        self.assertEqual(secrets, {"tls": "srdh-tls", "tokens": "srdh-tokens"})
        # Replicas over one shared store: every pod mounts the same ReadWriteMany claim, and
        # names itself in it by its pod name.
        self.assertGreater(sts["spec"]["replicas"], 1)
        self.assertNotIn("volumeClaimTemplates", sts["spec"], "a claim per pod would give each its own store")
        claims = {v["name"]: v["persistentVolumeClaim"]["claimName"] for v in pod["volumes"] if "persistentVolumeClaim" in v}
        pvc = kinds["PersistentVolumeClaim"]
        self.assertEqual(claims, {"data": pvc["metadata"]["name"]})
        self.assertEqual(pvc["spec"]["accessModes"], ["ReadWriteMany"])
        env = {e["name"]: e for e in c["env"]}
        self.assertEqual(env["POD_NAME"]["valueFrom"]["fieldRef"]["fieldPath"], "metadata.name")
        self.assertIn("--replica-name=$(POD_NAME)", c["args"])
        self.assertRegex(args, r"--poll-seconds=\d")
        annotations = sts["spec"]["template"]["metadata"]["annotations"]
        self.assertEqual(annotations["prometheus.io/scrape"], "true")
        self.assertIn(f"--metrics-listen=0.0.0.0:{annotations['prometheus.io/port']}", args)
        policy = kinds["NetworkPolicy"]["spec"]
        self.assertEqual(policy["egress"], [], "the server calls no one")

    def test_single_node_overlay(self):
        kinds = self.check(kustomize(os.path.join(K8S, "overlays/single-node")))
        self.assertNotIn("PodDisruptionBudget", kinds, "one node: no budget that blocks draining it")
        c = kinds["StatefulSet"]["spec"]["template"]["spec"]["containers"][0]
        self.assertEqual(c["resources"]["limits"]["memory"], "4Gi")
        self.assertIn("--memory-budget-mib=3072", c["args"])
        self.assertEqual(kinds["StatefulSet"]["spec"]["replicas"], 1)
        self.assertEqual(kinds["PersistentVolumeClaim"]["spec"]["accessModes"], ["ReadWriteOnce"])

    def test_a_bad_manifest_is_refused(self):
        # The validator is not a no-op: a misspelt field fails.
        docs = kustomize(os.path.join(K8S, "base"))
        sts = next(d for d in docs if d["kind"] == "StatefulSet")
        sts["spec"]["replicaz"] = 2
        with self.assertRaises(Exception):
            kubernetes_validate.validate(sts, KUBE_VERSION, strict=True)


class Dockerfile(unittest.TestCase):
    def setUp(self):
        with open(os.path.join(ROOT, "deploy/docker/Dockerfile")) as f:
            self.text = f.read()

    def test_builds_with_the_test_commands_scripts(self):
        with open(os.path.join(ROOT, "deploy/test.sh")) as f:
            test_sh = f.read()
        for script in ("deploy/install-deps.sh", "deploy/install-go-tools.sh", "deploy/build.sh"):
            self.assertIn(script, test_sh, f"the test command runs {script}")
            self.assertIn(script, self.text, f"the Dockerfile runs {script}")
        self.assertEqual(len(re.findall(r"^FROM debian:12", self.text, re.M)), 2, "multi-stage, on Debian 12")

    def test_runs_as_non_root_and_is_health_checked(self):
        user = re.findall(r"^USER (\S+)", self.text, re.M)
        self.assertTrue(user and not user[-1].startswith(("root", "0")), user)
        self.assertRegex(self.text, r"HEALTHCHECK[^\n]*\n?[^\n]*grpc-health-probe")

    def test_dockerignore_keeps_build_outputs_out(self):
        with open(os.path.join(ROOT, ".dockerignore")) as f:
            ignore = f.read().split()
        for p in ("build/", ".venv/", ".tools/", ".git", "tests/browser/node_modules/"):
            self.assertIn(p, ignore)


if __name__ == "__main__":
    unittest.main(verbosity=2)
