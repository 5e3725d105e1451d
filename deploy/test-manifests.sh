#!/usr/bin/env bash
# deploy/test-manifests.sh SERVER_BINARY: checks deploy/k8s (both overlays, rendered with
# `kubectl kustomize`) and deploy/compose.yaml against what SERVER_BINARY really exposes, then
# validates every rendered object against the Kubernetes API schemas offline.
#
#  - flags: every key of the ConfigMap's server.toml and every flag in the container's args (and
#    compose's commands) is a long flag of `SERVER_BINARY --help`;
#  - ports: container ports = server.toml's listen / metrics-listen = probe ports = Service
#    targetPorts = the Prometheus annotation (and compose's ports and prometheus.yml targets);
#  - a live server per overlay: SERVER_BINARY --random-weights tiny:1 with the rendered
#    server.toml (ports rewritten to free loopback ones) and the rendered args (--checkpoint and
#    --device cuda swapped for the random network on cpu), the image's SM4DEPTH_* variables set to
#    other ports (the file must win over them, as in the pod). Over its gRPC port each probe's
#    grpc.health.v1 service must answer SERVING (and an unknown service NOT_FOUND); its /metrics
#    must carry the HPA's metric as a gauge; max-batch-size and log-format must show in its log;
#    SIGTERM must end it with 0 within the grace period;
#  - drain arithmetic: terminationGracePeriodSeconds = preStop sleep + shutdown-grace-ms + 2 s +
#    a margin of 1..15 s; securityContext, resources, PVC mounted read-only at /models;
#  - schemas: kubernetes-models (npm; JSON schemas of the Kubernetes API, compiled validators)
#    for types, enums and required fields, plus a strict pass that rejects unknown fields (as the
#    API server's strict field validation does). A self-test then requires broken copies of the
#    accepted objects (a string port, a misspelt field, a bad enum, an unknown kind) rejected;
#  - compose.yaml: the same flag, port and mount checks, and `docker-compose config -q` (also
#    with --profile gpu) where docker-compose or `docker compose` is installed (skipped if not).
#
# The npm packages (deploy/schema/package-lock.json) are installed with `npm ci` once into
# ${SM4DEPTH_SCHEMA_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/sm4depth-deploy-schema}/<lock hash>,
# never into the source tree. Exit 0 when all pass; otherwise 1 with a one-line reason.
# SM4DEPTH_MANIFESTS_TRACE=1 prints the time of each phase.
set -euo pipefail

fail() { echo "test-manifests: FAIL: $*" >&2; exit 1; }

[[ $# -eq 1 ]] || fail "usage: bash deploy/test-manifests.sh SERVER_BINARY"
server="$1"
[[ "$server" == */* ]] || server="$(command -v "$server" || true)"
[[ -n "$server" && -x "$server" && -f "$server" ]] || fail "server binary '$1' not found or not executable"
server="$(readlink -f "$server")"

cd "$(dirname "$(readlink -f "${BASH_SOURCE[0]}")")"   # deploy/

# kubectl is not a Debian package (Debian's kubernetes-client is 1.20, whose kustomize v2.0.3
# predates `labels` and `patches`): without kubectl >= 1.21 the test says so and exits 77, which
# CTest reports as skipped (SKIP_RETURN_CODE), never as passed. node and npm come from
# scripts/install-deps.sh.
skip() { echo "test-manifests: SKIPPED: $*"; exit 77; }
command -v kubectl >/dev/null || skip "kubectl is not installed (install kubectl >= 1.21 to check deploy/k8s)"
kminor="$(kubectl version --client -o json 2>/dev/null | sed -n 's/.*"minor": *"\([0-9]*\).*/\1/p' | head -n1)"
[[ -n "$kminor" && "$kminor" -ge 21 ]] ||
  skip "kubectl $(kubectl version --client 2>/dev/null | head -n1) is older than 1.21 (its kustomize cannot render deploy/k8s)"
for tool in node npm; do
  command -v "$tool" >/dev/null || fail "$tool is not installed (bash scripts/install-deps.sh)"
done

# --- npm packages, outside the source tree, keyed by the lock file -----------------------------
cache_root="${SM4DEPTH_SCHEMA_CACHE:-${XDG_CACHE_HOME:-${HOME:-/tmp}/.cache}/sm4depth-deploy-schema}"
lock_hash="$(sha256sum schema/package-lock.json | cut -c1-16)"
schema_dir="$cache_root/$lock_hash"
if [[ ! -f "$schema_dir/.installed" ]]; then
  mkdir -p "$cache_root" || fail "cannot create the npm cache directory $cache_root"
  staging="$(mktemp -d "$cache_root/.install.XXXXXX")"
  chmod 755 "$staging"
  cp schema/package.json schema/package-lock.json "$staging/"
  if ! (cd "$staging" && npm ci --no-audit --no-fund --ignore-scripts --loglevel=error) \
      >"$staging/npm-ci.log" 2>&1; then
    reason="$(grep -m1 -i 'err' "$staging/npm-ci.log" || tail -n1 "$staging/npm-ci.log")"
    rm -rf "$staging"
    fail "npm ci of deploy/schema failed: $reason"
  fi
  touch "$staging/.installed"
  [[ -f "$schema_dir/.installed" ]] || rm -rf "$schema_dir"   # a half-made one from elsewhere
  # Atomic: a concurrent run that got there first wins, this copy goes.
  mv -T "$staging" "$schema_dir" 2>/dev/null || rm -rf "$staging"
  [[ -f "$schema_dir/.installed" ]] || fail "npm packages missing from $schema_dir"
fi

work="$(mktemp -d "${TMPDIR:-/tmp}/sm4depth-manifests.XXXXXX")"
trap 'rm -rf "$work"' EXIT

for overlay in cpu gpu; do
  kubectl kustomize "k8s/overlays/$overlay" >"$work/$overlay.yaml" 2>"$work/kustomize.err" \
    || fail "kubectl kustomize k8s/overlays/$overlay: $(head -n1 "$work/kustomize.err")"
done
"$server" --help >"$work/help.txt" 2>&1 || fail "$server --help exited non-zero"

cat >"$work/check.cjs" <<'NODE'
'use strict';
// The checks of deploy/test-manifests.sh. argv: WORK_DIR SERVER_BINARY; cwd: deploy/.
const fs = require('fs');
const path = require('path');
const net = require('net');
const http = require('http');
const http2 = require('http2');
const { spawn, spawnSync } = require('child_process');
const { createRequire } = require('module');

const [workDir, serverBin] = process.argv.slice(2);
const req = createRequire(path.join(process.env.SCHEMA_DIR, 'package.json'));
const YAML = req('yaml');
const kmVersion = req('kubernetes-models/package.json').version;

let passed = 0;
class Failure extends Error {}
function fail(msg) { throw new Failure(msg); }
function check(cond, msg) { if (!cond) fail(msg); passed++; }
const deepCopy = (x) => JSON.parse(JSON.stringify(x));
const tStart = Date.now();
// SM4DEPTH_MANIFESTS_TRACE=1: the time of each phase on stderr.
const trace = (what) => { if (process.env.SM4DEPTH_MANIFESTS_TRACE) console.error(`[${((Date.now() - tStart) / 1000).toFixed(1)} s] ${what}`); };

// ---------------------------------------------------------------------------------------------
// The server's flags, from --help: "--name TYPE=DEFAULT" (CLI11's layout).
const helpText = fs.readFileSync(path.join(workDir, 'help.txt'), 'utf8');
const flags = new Map();  // name -> default string or undefined
for (const m of helpText.matchAll(/(?:^|[\s,])--([a-z][a-z0-9-]*)(?:\s+[A-Z]+(?::\{[^}]*\})?(?:=(\S+))?)?/g)) {
  if (!flags.has(m[1])) flags.set(m[1], m[2]);
}
check(flags.has('listen') && flags.has('config') && flags.has('shutdown-grace-ms'),
      `${serverBin} --help lists no --listen/--config/--shutdown-grace-ms`);
const notInConfig = new Set(['help', 'version', 'config']);
const HEALTH_SERVICE = 'sm4depth.v1.DepthService';

// ---------------------------------------------------------------------------------------------
// server.toml: the subset CLI11 reads; anything else is refused here.
function parseToml(text, where) {
  const keys = new Map();
  text.split('\n').forEach((line, i) => {
    const s = line.trim();
    if (s === '' || s.startsWith('#')) return;
    if (s.startsWith('[')) fail(`${where}:${i + 1}: a [section]: CLI11 reads its keys as section.key and ignores them`);
    const m = s.match(/^([A-Za-z0-9_-]+)\s*=\s*(.*?)\s*(#.*)?$/);
    if (!m) fail(`${where}:${i + 1}: not "key = value": ${s}`);
    const [, key, raw] = m;
    let value;
    if (/^"(?:[^"\\]|\\.)*"$/.test(raw)) value = JSON.parse(raw);
    else if (/^'[^']*'$/.test(raw)) value = raw.slice(1, -1);
    else if (/^[+-]?\d[\d_]*$/.test(raw)) value = Number(raw.replace(/_/g, ''));
    else if (/^[+-]?\d+(\.\d+)?([eE][+-]?\d+)?$/.test(raw)) value = Number(raw);
    else if (raw === 'true' || raw === 'false') value = raw === 'true';
    else fail(`${where}:${i + 1}: value of ${key} is not a string, number or boolean: ${raw}`);
    if (keys.has(key)) fail(`${where}:${i + 1}: ${key} given twice`);
    keys.set(key, { value, line: i });
  });
  return keys;
}

function parseArgs(args, where) {
  const out = new Map();
  for (let i = 0; i < args.length; i++) {
    const a = String(args[i]);
    const m = a.match(/^--([a-z][a-z0-9-]*)(?:=(.*))?$/);
    if (!m) fail(`${where}: argument "${a}" is not a --flag (or follows a flag without a value)`);
    if (!flags.has(m[1])) fail(`${where}: --${m[1]} is not a flag of sm4depth-server (--help)`);
    let value = m[2];
    if (value === undefined && i + 1 < args.length && !String(args[i + 1]).startsWith('--')) value = String(args[++i]);
    out.set(m[1], value === undefined ? true : value);
  }
  return out;
}

function hostPort(addr, where) {
  const m = String(addr).match(/^(\[[^\]]*\]|[^:]*):(\d+)$/);
  if (!m) fail(`${where}: "${addr}" is not HOST:PORT`);
  return { host: m[1], port: Number(m[2]) };
}

function quantity(q) {
  const m = String(q).match(/^(\d+(?:\.\d+)?)(m|k|M|G|T|Ki|Mi|Gi|Ti)?$/);
  if (!m) fail(`resource quantity "${q}" not understood`);
  const mult = { m: 1e-3, k: 1e3, M: 1e6, G: 1e9, T: 1e12, Ki: 1024, Mi: 1024 ** 2, Gi: 1024 ** 3, Ti: 1024 ** 4 };
  return Number(m[1]) * (m[2] ? mult[m[2]] : 1);
}

const subset = (sel, labels) => sel && Object.keys(sel).length > 0 &&
  Object.entries(sel).every(([k, v]) => labels && labels[k] === v);

function loadDocs(file) {
  const docs = YAML.parseAllDocuments(fs.readFileSync(file, 'utf8'), { merge: true });
  for (const d of docs) if (d.errors.length) fail(`${file}: ${d.errors[0].message}`);
  return docs.map((d) => d.toJS()).filter((d) => d !== null);
}

// ---------------------------------------------------------------------------------------------
// Schema validation: kubernetes-models' compiled validators, and a strict pass for unknown
// fields. The validators read each property their schema knows (and enumerate the keys of
// maps), so an own key of an object that the validator looked into but never read is a field
// the API does not have. Objects the validator never looked into are free-form and skipped.
function modelFor(apiVersion, kind) {
  if (typeof apiVersion !== 'string' || typeof kind !== 'string') return null;
  let mod;
  try { mod = req(`kubernetes-models/${apiVersion}`); } catch { return null; }
  const cls = mod[kind];
  return cls && cls.apiVersion === apiVersion && cls.kind === kind ? cls : null;
}

function validateObject(obj) {
  const cls = modelFor(obj.apiVersion, obj.kind);
  if (!cls) return [`${obj.apiVersion}/${obj.kind} is not a kind of the Kubernetes API`];
  const seen = new WeakMap();  // target -> { read: Set, enumerated: bool }
  const proxies = new WeakMap();
  const wrap = (v) => {
    if (v === null || typeof v !== 'object') return v;
    if (proxies.has(v)) return proxies.get(v);
    const rec = { read: new Set(), enumerated: false };
    seen.set(v, rec);
    const p = new Proxy(v, {
      get(t, k, r) { if (typeof k === 'string') rec.read.add(k); return wrap(Reflect.get(t, k, r)); },
      has(t, k) { if (typeof k === 'string') rec.read.add(k); return Reflect.has(t, k); },
      ownKeys(t) { rec.enumerated = true; return Reflect.ownKeys(t); },
    });
    proxies.set(v, p);
    return p;
  };
  const data = deepCopy(obj);
  const errors = [];
  try { cls.prototype.validate.call(wrap(data)); } catch (e) { errors.push(e.message); }
  const walk = (v, where) => {
    if (v === null || typeof v !== 'object') return;
    if (Array.isArray(v)) { v.forEach((x, i) => walk(x, `${where}/${i}`)); return; }
    const rec = seen.get(v);
    if (!rec || (rec.read.size === 0 && !rec.enumerated)) return;
    for (const k of Object.keys(v)) {
      if (!rec.enumerated && !rec.read.has(k)) errors.push(`${where}/${k}: unknown field "${k}"`);
      else walk(v[k], `${where}/${k}`);
    }
  };
  walk(data, '');
  return errors;
}

function selfTest(deployment, service) {
  check(validateObject(deployment).length === 0, 'self-test: the rendered Deployment is not valid');
  const cases = [
    ['a string containerPort', deployment, (d) => { d.spec.template.spec.containers[0].ports[0].containerPort = '50051'; }],
    ['a misspelt probe field (grpc.servce)', deployment, (d) => { d.spec.template.spec.containers[0].readinessProbe.grpc.servce = 'x'; }],
    ['an unknown field in the pod spec', deployment, (d) => { d.spec.template.spec.terminationGracePeriod = 40; }],
    ['a missing required field (container name)', deployment, (d) => { delete d.spec.template.spec.containers[0].name; }],
    ['a bad enum (Service protocol "HTTP")', service, (s) => { s.spec.ports[0].protocol = 'HTTP'; }],
    ['an unknown kind', service, (s) => { s.kind = 'Servise'; }],
  ];
  for (const [what, base, breakIt] of cases) {
    const broken = deepCopy(base);
    breakIt(broken);
    check(validateObject(broken).length > 0, `self-test: the validator accepted ${what}`);
  }
}

// ---------------------------------------------------------------------------------------------
// Static checks of one rendered overlay; returns what the live run needs.
function checkOverlay(name, docs) {
  const where = `overlay ${name}`;
  const byKind = (kind) => docs.filter((d) => d.kind === kind);
  const one = (kind, pred = () => true) => {
    const found = byKind(kind).filter(pred);
    if (found.length !== 1) fail(`${where}: expected one ${kind}, found ${found.length}`);
    return found[0];
  };
  for (const d of docs) check(d.metadata && d.metadata.name, `${where}: an object without metadata.name`);

  const dep = one('Deployment');
  const pod = dep.spec.template.spec;
  const labels = dep.spec.template.metadata.labels;
  check(subset(dep.spec.selector.matchLabels, labels), `${where}: the Deployment's selector does not match its pod labels`);
  const c = (pod.containers || []).find((x) => x.name === 'server');
  if (!c) fail(`${where}: no container "server"`);

  // Image and device.
  const image = String(c.image);
  const args = parseArgs(c.args || [], `${where}: container args`);
  check(!c.command, `${where}: container command set (the image's ENTRYPOINT is sm4depth-server; use args)`);

  // The ConfigMap and its server.toml.
  const mounts = new Map((c.volumeMounts || []).map((m) => [m.name, m]));
  const volumes = new Map((pod.volumes || []).map((v) => [v.name, v]));
  const configPath = args.get('config');
  if (typeof configPath !== 'string') fail(`${where}: no --config FILE in the container args`);
  const cfgMount = [...mounts.values()].find((m) => configPath.startsWith(m.mountPath.replace(/\/?$/, '/')));
  if (!cfgMount) fail(`${where}: --config ${configPath} is under no volume mount`);
  const cfgVol = volumes.get(cfgMount.name);
  if (!cfgVol || !cfgVol.configMap) fail(`${where}: --config ${configPath} is not on a configMap volume`);
  const cm = one('ConfigMap', (x) => x.metadata.name === cfgVol.configMap.name);
  const cfgKey = configPath.slice(cfgMount.mountPath.replace(/\/?$/, '/').length);
  const item = (cfgVol.configMap.items || []).find((i) => i.path === cfgKey);
  const tomlText = cm.data && cm.data[item ? item.key : cfgKey];
  if (typeof tomlText !== 'string') fail(`${where}: ConfigMap ${cm.metadata.name} has no key ${cfgKey} for --config ${configPath}`);
  const toml = parseToml(tomlText, `${where}: ${cm.metadata.name}/${cfgKey}`);
  for (const key of toml.keys()) {
    check(flags.has(key) && !notInConfig.has(key), `${where}: server.toml key "${key}" is not a flag of sm4depth-server (--help)`);
    check(!args.has(key), `${where}: --${key} is set both in the args and in server.toml`);
  }
  const eff = (key) => (args.has(key) ? args.get(key) : toml.has(key) ? toml.get(key).value : flags.get(key));

  // Ports: container ports = server.toml = probes = Services = the scrape annotation.
  const ports = new Map((c.ports || []).map((p) => [p.name, p.containerPort]));
  const grpcPort = ports.get('grpc');
  const metricsPort = ports.get('metrics');
  check(Number.isInteger(grpcPort) && Number.isInteger(metricsPort), `${where}: container ports "grpc" and "metrics" missing`);
  check(toml.has('listen') && toml.has('metrics-listen'), `${where}: server.toml must set listen and metrics-listen explicitly`);
  const listen = hostPort(eff('listen'), `${where}: listen`);
  const mlisten = hostPort(eff('metrics-listen'), `${where}: metrics-listen`);
  check(listen.port === grpcPort, `${where}: listen port ${listen.port} != containerPort grpc ${grpcPort}`);
  check(mlisten.port === metricsPort, `${where}: metrics-listen port ${mlisten.port} != containerPort metrics ${metricsPort}`);
  for (const [what, hp] of [['listen', listen], ['metrics-listen', mlisten]]) {
    check(['0.0.0.0', '[::]', ''].includes(hp.host), `${where}: ${what} host ${hp.host} is not a wildcard (probes and Services reach the pod IP)`);
  }

  const probeServices = new Set();
  for (const kind of ['startupProbe', 'readinessProbe', 'livenessProbe']) {
    const p = c[kind];
    if (!p || !p.grpc) fail(`${where}: ${kind} is not a grpc (grpc.health.v1) probe`);
    check(p.grpc.port === grpcPort, `${where}: ${kind} port ${p.grpc.port} != containerPort grpc ${grpcPort}`);
    probeServices.add(p.grpc.service === undefined ? '' : p.grpc.service);
  }
  check(c.readinessProbe.grpc.service === HEALTH_SERVICE, `${where}: readinessProbe service "${c.readinessProbe.grpc.service}" is not ${HEALTH_SERVICE}`);
  const sp = c.startupProbe;
  const startupBudget = (sp.periodSeconds || 10) * (sp.failureThreshold || 3) + (sp.initialDelaySeconds || 0);
  check(startupBudget >= 120, `${where}: the startupProbe allows ${startupBudget} s, under 120 s for loading the model`);

  const ann = dep.spec.template.metadata.annotations || {};
  check(ann['prometheus.io/scrape'] === 'true', `${where}: prometheus.io/scrape is not "true"`);
  check(Number(ann['prometheus.io/port']) === metricsPort, `${where}: prometheus.io/port ${ann['prometheus.io/port']} != containerPort metrics ${metricsPort}`);
  const scrapePath = ann['prometheus.io/path'] || '/metrics';

  const services = byKind('Service');
  const targetOf = (p) => (typeof p.targetPort === 'string' ? ports.get(p.targetPort) : p.targetPort === undefined ? p.port : p.targetPort);
  let headless = null; let clusterIp = null;
  for (const s of services) {
    const sw = `${where}: Service ${s.metadata.name}`;
    check(subset(s.spec.selector, labels), `${sw}: selector does not match the pod labels`);
    const g = (s.spec.ports || []).find((p) => p.name === 'grpc');
    if (!g) fail(`${sw}: no port named grpc`);
    check(targetOf(g) === grpcPort, `${sw}: grpc targetPort ${g.targetPort} is not containerPort ${grpcPort}`);
    for (const p of s.spec.ports) check(targetOf(p) === ports.get(p.name), `${sw}: port ${p.name} targets ${p.targetPort}, not the container port of that name`);
    if (s.spec.clusterIP === 'None') headless = s; else clusterIp = s;
  }
  check(headless && !headless.spec.publishNotReadyAddresses, `${where}: no headless Service (clusterIP: None) publishing only ready pods`);
  check(clusterIp && (clusterIp.spec.ports || []).some((p) => p.name === 'metrics'), `${where}: no ClusterIP Service with grpc and metrics ports`);

  const pdb = one('PodDisruptionBudget');
  check(subset(pdb.spec.selector.matchLabels, labels), `${where}: the PodDisruptionBudget's selector does not match the pod labels`);
  check((pdb.spec.minAvailable === undefined) !== (pdb.spec.maxUnavailable === undefined),
        `${where}: the PodDisruptionBudget needs one of minAvailable and maxUnavailable (the API refuses both)`);

  // Drain arithmetic.
  const pre = c.lifecycle && c.lifecycle.preStop;
  let sleepS = null;
  if (pre && pre.sleep) sleepS = Number(pre.sleep.seconds);
  else if (pre && pre.exec) {
    const m = (pre.exec.command || []).join(' ').match(/(?:^|\s|-c\s+)sleep\s+(\d+)\s*$/);
    if (m) sleepS = Number(m[1]);
  }
  check(Number.isInteger(sleepS) && sleepS >= 3 && sleepS <= 30, `${where}: preStop is not a sleep of 3..30 s (endpoints and DNS need a few seconds to drop the pod)`);
  const graceMs = Number(eff('shutdown-grace-ms'));
  check(Number.isFinite(graceMs) && graceMs > 0, `${where}: shutdown-grace-ms unknown`);
  const need = sleepS + graceMs / 1000 + 2;
  const tgps = pod.terminationGracePeriodSeconds;
  check(Number.isInteger(tgps) && tgps > need && tgps <= need + 15,
        `${where}: terminationGracePeriodSeconds ${tgps} is not preStop ${sleepS} s + shutdown-grace-ms ${graceMs / 1000} s + 2 s + a margin of 1..15 s (${need + 1}..${need + 15})`);

  // securityContext, the container's over the pod's.
  const psc = pod.securityContext || {}; const csc = c.securityContext || {};
  const sc = (k) => (csc[k] !== undefined ? csc[k] : psc[k]);
  check(sc('runAsNonRoot') === true, `${where}: runAsNonRoot is not true`);
  check(sc('runAsUser') === 10001, `${where}: runAsUser is ${sc('runAsUser')}, not the image's 10001`);
  check(sc('runAsGroup') === undefined || sc('runAsGroup') === 10001, `${where}: runAsGroup is not 10001`);
  check(csc.readOnlyRootFilesystem === true, `${where}: readOnlyRootFilesystem is not true`);
  check(csc.allowPrivilegeEscalation === false, `${where}: allowPrivilegeEscalation is not false`);
  check(csc.privileged !== true, `${where}: the container is privileged`);
  check(csc.capabilities && (csc.capabilities.drop || []).includes('ALL') && !(csc.capabilities.add || []).length,
        `${where}: capabilities do not drop ALL (or add some)`);
  check((sc('seccompProfile') || {}).type === 'RuntimeDefault', `${where}: seccompProfile is not RuntimeDefault`);
  check(pod.enableServiceLinks === false, `${where}: enableServiceLinks is not false (service-link SM4DEPTH_* variables)`);
  const tmp = [...mounts.values()].find((m) => m.mountPath === '/tmp');
  check(tmp && volumes.get(tmp.name) && volumes.get(tmp.name).emptyDir, `${where}: no emptyDir at /tmp beside the read-only root`);

  // Resources.
  const res = c.resources || {};
  for (const r of ['cpu', 'memory']) {
    check(res.requests && res.requests[r] !== undefined && res.limits && res.limits[r] !== undefined, `${where}: ${r} request or limit missing`);
    check(quantity(res.limits[r]) >= quantity(res.requests[r]), `${where}: ${r} limit below its request`);
  }
  const threads = Number(eff('threads'));
  check(threads >= 1 && threads <= quantity(res.limits.cpu),
        `${where}: threads ${threads} is not 1..the CPU limit ${res.limits.cpu} (0 means one per core of the node)`);

  // Models: a PVC mounted read-only at /models holding the checkpoint.
  const mm = mounts.get('models');
  check(mm && mm.mountPath === '/models' && mm.readOnly === true, `${where}: volume "models" not mounted read-only at /models`);
  const mv = volumes.get('models');
  check(mv && mv.persistentVolumeClaim && mv.persistentVolumeClaim.readOnly === true, `${where}: volume "models" is not a read-only persistentVolumeClaim`);
  const pvc = one('PersistentVolumeClaim', (x) => x.metadata.name === mv.persistentVolumeClaim.claimName);
  check(((pvc.spec.resources || {}).requests || {}).storage !== undefined, `${where}: PVC ${pvc.metadata.name} requests no storage`);
  check((pvc.spec.accessModes || []).some((m) => m === 'ReadOnlyMany' || m === 'ReadWriteMany'),
        `${where}: PVC ${pvc.metadata.name} is not ReadOnlyMany/ReadWriteMany (replicas on several nodes mount it)`);
  const ckpt = args.get('checkpoint');
  check(typeof ckpt === 'string' && ckpt.startsWith('/models/'), `${where}: --checkpoint ${ckpt} is not under /models`);

  // HPA.
  const hpa = one('HorizontalPodAutoscaler');
  check(hpa.apiVersion === 'autoscaling/v2', `${where}: the HPA is not autoscaling/v2`);
  const ref = hpa.spec.scaleTargetRef;
  check(ref.kind === 'Deployment' && ref.apiVersion === 'apps/v1' && ref.name === dep.metadata.name, `${where}: the HPA scales ${ref.kind}/${ref.name}, not the Deployment`);
  const pm = (hpa.spec.metrics || []).filter((m) => m.type === 'Pods');
  check(pm.length === 1, `${where}: the HPA has no (single) Pods metric`);
  const metricName = pm[0].pods.metric.name;
  const target = pm[0].pods.target;
  check(target.type === 'AverageValue', `${where}: the HPA's Pods target is not an AverageValue`);
  const tv = quantity(target.averageValue);
  check(tv > 0 && tv <= Number(eff('max-queue-frames')), `${where}: HPA target ${target.averageValue} is not within 0..max-queue-frames ${eff('max-queue-frames')} (never reached)`);
  check((hpa.spec.minReplicas || 1) >= 2, `${where}: HPA minReplicas under 2 (the PDB would block every drain)`);
  check(dep.spec.replicas === undefined, `${where}: the Deployment sets replicas beside its HPA (every kubectl apply would reset the HPA's count)`);

  // Per overlay: image, device, GPU.
  const device = String(eff('device'));
  const gpu = (res.limits || {})['nvidia.com/gpu'];
  if (name === 'gpu') {
    check(/^cuda(:\d+)?$/.test(device), `${where}: --device is ${device}, not cuda`);
    check(/^sm4depth:cuda$/.test(image), `${where}: image ${image} is not sm4depth:cuda`);
    check(gpu !== undefined && quantity(gpu) >= 1, `${where}: no nvidia.com/gpu limit`);
    const gr = (res.requests || {})['nvidia.com/gpu'];
    check(gr === undefined || quantity(gr) === quantity(gpu), `${where}: nvidia.com/gpu request differs from its limit`);
  } else {
    check(device === 'cpu', `${where}: --device is ${device}, not cpu`);
    check(/^sm4depth:latest$/.test(image), `${where}: image ${image} is not sm4depth:latest`);
    check(gpu === undefined, `${where}: a CPU overlay asking for nvidia.com/gpu`);
  }

  return { name, dep, c, args, tomlText, toml, probeServices, metricName, scrapePath, eff, graceMs };
}

// ---------------------------------------------------------------------------------------------
// Live checks against a running server.
function freePort() {
  return new Promise((resolve, reject) => {
    const s = net.createServer();
    s.on('error', reject);
    s.listen(0, '127.0.0.1', () => { const { port } = s.address(); s.close(() => resolve(port)); });
  });
}

function varint(n) { const b = []; do { let x = n & 0x7f; n >>>= 7; if (n) x |= 0x80; b.push(x); } while (n); return Buffer.from(b); }

// grpc.health.v1.Health/Check over h2c, as kubelet's grpc probe sends it.
function healthCheck(port, service, timeoutMs = 3000) {
  return new Promise((resolve) => {
    let done = false;
    const finish = (r) => { if (!done) { done = true; try { client.close(); } catch {} resolve(r); } };
    const client = http2.connect(`http://127.0.0.1:${port}`);
    client.on('error', (e) => finish({ error: e.message }));
    const svc = Buffer.from(service, 'utf8');
    const msg = svc.length ? Buffer.concat([Buffer.from([0x0a]), varint(svc.length), svc]) : Buffer.alloc(0);
    const prefix = Buffer.alloc(5); prefix.writeUInt32BE(msg.length, 1);
    const rq = client.request({ ':method': 'POST', ':path': '/grpc.health.v1.Health/Check', 'content-type': 'application/grpc', te: 'trailers' });
    let headers = {}; let trailers = {}; const body = [];
    rq.on('response', (h) => { headers = h; });
    rq.on('trailers', (t) => { trailers = t; });
    rq.on('data', (d) => body.push(d));
    rq.on('error', (e) => finish({ error: e.message }));
    rq.on('end', () => {
      const st = trailers['grpc-status'] !== undefined ? trailers['grpc-status'] : headers['grpc-status'];
      const b = Buffer.concat(body);
      let status = 0;  // UNKNOWN: an empty message
      if (b.length >= 7 && b[5] === 0x08) status = b[6];
      finish({ grpcStatus: Number(st), status });
    });
    rq.setTimeout(timeoutMs, () => { rq.close(); finish({ error: 'timeout' }); });
    rq.end(Buffer.concat([prefix, msg]));
  });
}

function httpGet(port, p) {
  return new Promise((resolve) => {
    const r = http.get({ host: '127.0.0.1', port, path: p, timeout: 5000 }, (res) => {
      let s = ''; res.on('data', (d) => { s += d; }); res.on('end', () => resolve({ code: res.statusCode, body: s }));
    });
    r.on('error', (e) => resolve({ error: e.message }));
    r.on('timeout', () => { r.destroy(); resolve({ error: 'timeout' }); });
  });
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

async function liveCheck(o, adapterValues) {
  const where = `overlay ${o.name} (live server)`;
  const [gp, mp, envG, envM] = [await freePort(), await freePort(), await freePort(), await freePort()];
  // The rendered server.toml, with only listen and metrics-listen moved to loopback ports.
  const lines = o.tomlText.split('\n');
  lines[o.toml.get('listen').line] = `listen = "127.0.0.1:${gp}"`;
  lines[o.toml.get('metrics-listen').line] = `metrics-listen = "127.0.0.1:${mp}"`;
  const tomlPath = path.join(workDir, `server-${o.name}.toml`);
  fs.writeFileSync(tomlPath, lines.join('\n'));
  // The rendered args, but the random network on cpu.
  const argv = [];
  for (const [k, v] of o.args) {
    if (k === 'config') argv.push('--config', tomlPath);
    else if (k === 'checkpoint') argv.push('--random-weights', 'tiny:1');
    else if (k === 'device') argv.push('--device', 'cpu');
    else if (v === true) argv.push(`--${k}`);
    else argv.push(`--${k}`, String(v));
  }
  const env = { ...process.env, SM4DEPTH_LISTEN: `127.0.0.1:${envG}`, SM4DEPTH_METRICS_LISTEN: `127.0.0.1:${envM}` };
  const child = spawn(serverBin, argv, { env, stdio: ['ignore', 'pipe', 'pipe'] });
  let log = ''; let exit = null;
  child.stdout.on('data', (d) => { log += d; });
  child.stderr.on('data', (d) => { log += d; });
  const exited = new Promise((r) => child.on('exit', (code, sig) => { exit = { code, sig }; r(); }));
  const lastLine = () => log.trim().split('\n').pop();
  try {
    const t0 = Date.now();
    let h = null;
    while (Date.now() - t0 < 90000) {
      if (exit) fail(`${where}: the server exited ${exit.code} with the rendered server.toml: ${lastLine()}`);
      h = await healthCheck(gp, HEALTH_SERVICE, 1000);
      if (h.grpcStatus === 0 && h.status === 1) break;
      await sleep(250);
    }
    check(h && h.grpcStatus === 0 && h.status === 1,
          `${where}: not SERVING on listen 127.0.0.1:${gp} from server.toml within 90 s (${JSON.stringify(h)}; env SM4DEPTH_LISTEN won over the file?)`);
    for (const svc of o.probeServices) {
      const r = await healthCheck(gp, svc);
      check(r.grpcStatus === 0 && r.status === 1, `${where}: probe service "${svc}" is not SERVING (${JSON.stringify(r)})`);
    }
    const bogus = await healthCheck(gp, 'no.such.Service');
    check(bogus.grpcStatus === 5, `${where}: an unknown health service was not NOT_FOUND (${JSON.stringify(bogus)}): the health check proves nothing`);

    const m = await httpGet(mp, o.scrapePath);
    check(m.code === 200, `${where}: GET ${o.scrapePath} on metrics-listen 127.0.0.1:${mp}: ${m.code || m.error}`);
    const samples = new Set(); const types = new Map();
    for (const line of m.body.split('\n')) {
      const t = line.match(/^# TYPE (\S+) (\S+)/);
      if (t) types.set(t[1], t[2]);
      else if (line && !line.startsWith('#')) samples.add(line.split(/[{ ]/)[0]);
    }
    check(samples.has(o.metricName), `${where}: the HPA metric ${o.metricName} is not in the server's /metrics`);
    check(types.get(o.metricName) === 'gauge', `${where}: ${o.metricName} is a ${types.get(o.metricName)}, not a gauge (an AverageValue Pods target)`);
    const sq = adapterValues.rules.custom.map((r) => r.seriesQuery + ' ' + (r.name && r.name.as)).join(' ');
    check(sq.includes(o.metricName), `k8s/prometheus-adapter/values.yaml serves no ${o.metricName}`);

    // The file's settings took effect (CLI11 ignores unknown keys silently).
    const batch = log.match(/warming up batch sizes 1\.\.(\d+)/);
    if (batch) check(Number(batch[1]) === Number(o.eff('max-batch-size')), `${where}: warmed up batch sizes 1..${batch[1]}, not max-batch-size ${o.eff('max-batch-size')}`);
    if (o.eff('log-format') === 'json') {
      const ls = log.trim().split('\n').filter(Boolean);
      check(ls.some((l) => { try { return typeof JSON.parse(l).msg === 'string'; } catch { return false; } }) &&
            !ls.some((l) => /^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d+ (trace|debug|info|warning|error|critical) /.test(l)),
            `${where}: log-format json from server.toml did not take effect`);
    }

    // SIGTERM with nothing in flight: exit 0, well within the grace period.
    const ts = Date.now();
    child.kill('SIGTERM');
    let timer;
    await Promise.race([exited, new Promise((r) => { timer = setTimeout(r, o.graceMs + 5000); })]);
    clearTimeout(timer);
    check(exit !== null, `${where}: still running ${(o.graceMs + 5000) / 1000} s after SIGTERM`);
    check(exit.code === 0, `${where}: exited ${exit.code}${exit.sig ? ' (' + exit.sig + ')' : ''} after SIGTERM, not 0`);
    return Date.now() - ts;
  } finally {
    if (!exit) { child.kill('SIGKILL'); await exited; }
  }
}

// ---------------------------------------------------------------------------------------------
// compose.yaml and prometheus.yml against the same server.toml.
function checkCompose(baseToml) {
  const where = 'compose.yaml';
  const [compose] = loadDocs('compose.yaml');
  const svcs = compose.services || {};
  const listenPort = hostPort(baseToml.get('listen').value, where).port;
  const metricsPort = hostPort(baseToml.get('metrics-listen').value, where).port;
  const servers = ['server', 'server-gpu'];
  for (const s of servers) {
    const sv = svcs[s];
    if (!sv) fail(`${where}: no service ${s}`);
    const a = parseArgs(sv.command || [], `${where}: ${s}.command`);
    const vols = (sv.volumes || []).filter((v) => typeof v === 'object');
    const cfg = vols.find((v) => v.target === a.get('config'));
    check(cfg && path.resolve(cfg.source) === path.resolve('k8s/base/server.toml') && cfg.read_only,
          `${where}: ${s} --config is not k8s/base/server.toml mounted read-only`);
    check(vols.some((v) => v.target === '/models' && v.read_only === true), `${where}: ${s} has no read-only /models`);
    check(String(a.get('checkpoint')).startsWith('/models/'), `${where}: ${s} --checkpoint is not under /models`);
    const targets = (sv.ports || []).map((p) => Number(String(p).split(':').pop()));
    check(targets.includes(listenPort) && targets.includes(metricsPort), `${where}: ${s} does not publish container ports ${listenPort} and ${metricsPort}`);
    check(sv.read_only === true && String(sv.user).startsWith('10001') && (sv.cap_drop || []).includes('ALL'), `${where}: ${s} is not read_only, user 10001, cap_drop ALL`);
    check(JSON.stringify(sv.healthcheck && sv.healthcheck.test || []).includes('health'), `${where}: ${s} has no sm4depth health check`);
    const sg = String(sv.stop_grace_period || '10s').match(/^(\d+)s$/);
    check(sg && Number(sg[1]) >= Number(baseToml.has('shutdown-grace-ms') ? baseToml.get('shutdown-grace-ms').value : flags.get('shutdown-grace-ms')) / 1000 + 2,
          `${where}: ${s} stop_grace_period under shutdown-grace-ms + 2 s`);
  }
  check(parseArgs(svcs.server.command, where).get('device') !== 'cuda', `${where}: the default server is not on cpu`);
  const g = svcs['server-gpu'];
  check((g.profiles || []).includes('gpu') && !(svcs.server.profiles || []).length, `${where}: server-gpu is not under the gpu profile (or server is under one)`);
  check(/^cuda/.test(parseArgs(g.command, where).get('device')), `${where}: server-gpu is not --device cuda`);
  const devs = (((g.deploy || {}).resources || {}).reservations || {}).devices || [];
  check(devs.some((d) => d.driver === 'nvidia' && (d.capabilities || []).includes('gpu')), `${where}: server-gpu reserves no NVIDIA GPU`);
  const prom = svcs.prometheus;
  const pv = (prom && prom.volumes || []).find((v) => typeof v === 'object' && v.target === '/etc/prometheus/prometheus.yml');
  if (!pv) fail(`${where}: prometheus mounts no /etc/prometheus/prometheus.yml`);
  const [pcfg] = loadDocs(pv.source);
  const tg = new Set(pcfg.scrape_configs.flatMap((j) => (j.static_configs || []).flatMap((sc) => sc.targets)));
  for (const s of servers) check(tg.has(`${s}:${metricsPort}`), `${pv.source}: no scrape target ${s}:${metricsPort}`);
  check(pcfg.scrape_configs.every((j) => (j.metrics_path || '/metrics') === '/metrics'), `${pv.source}: metrics_path is not /metrics`);
}

function composeTool() {
  const tries = [['docker-compose', []], ['docker', ['compose']]];
  for (const [bin, pre] of tries) {
    const v = spawnSync(bin, [...pre, 'version'], { encoding: 'utf8' });
    if (v.status === 0) return [bin, pre, (v.stdout.split('\n')[0] || '').trim()];
  }
  return null;
}

// ---------------------------------------------------------------------------------------------
(async () => {
  const rendered = {};
  for (const o of ['cpu', 'gpu']) rendered[o] = loadDocs(path.join(workDir, `${o}.yaml`));

  for (const o of ['cpu', 'gpu']) {
    for (const d of rendered[o]) {
      const errs = validateObject(d);
      check(errs.length === 0, `overlay ${o}: ${d.kind} ${d.metadata && d.metadata.name}: ${errs[0]}`);
    }
  }
  // Then the validator must reject broken copies of objects it just accepted.
  selfTest(rendered.cpu.find((d) => d.kind === 'Deployment'), rendered.cpu.find((d) => d.kind === 'Service'));

  trace('schemas validated');
  const checked = ['cpu', 'gpu'].map((o) => checkOverlay(o, rendered[o]));
  const baseToml = parseToml(fs.readFileSync('k8s/base/server.toml', 'utf8'), 'k8s/base/server.toml');
  checkCompose(baseToml);
  const tool = composeTool();
  let composeNote = 'NOTE: no docker-compose / docker compose here (scripts/install-deps.sh installs docker-compose): compose.yaml checked by this script only';
  if (tool) {
    const [bin, pre, ver] = tool;
    for (const profile of [[], ['--profile', 'gpu']]) {
      const r = spawnSync(bin, [...pre, '-f', 'compose.yaml', ...profile, 'config', '-q'], { encoding: 'utf8' });
      check(r.status === 0, `${bin} ${pre.join(' ')} config ${profile.join(' ')}: ${(r.stderr || '').trim().split('\n')[0]}`);
    }
    composeNote = `compose.yaml accepted by ${ver}`;
  }

  trace('static and compose checks done');
  const [adapterValues] = loadDocs('k8s/prometheus-adapter/values.yaml');
  const drains = [];
  for (const o of checked) { drains.push(await liveCheck(o, adapterValues)); trace(`live server, overlay ${o.name}`); }

  console.log(`test-manifests: overlays cpu and gpu: ${rendered.cpu.length} + ${rendered.gpu.length} objects valid ` +
              `(kubernetes-models ${kmVersion}, strict fields); live server SERVING with server.toml, ` +
              `SIGTERM exit in ${drains.join(' / ')} ms; ${composeNote}`);
  console.log(`test-manifests: ${passed} passed, 0 failed`);
  process.exit(0);
})().catch((e) => {
  if (e instanceof Failure) console.error(`test-manifests: FAIL: ${e.message}`);
  else console.error(`test-manifests: FAIL: internal error: ${e && e.stack ? e.stack.split('\n').slice(0, 2).join(' ') : e}`);
  process.exit(1);
});
NODE

SCHEMA_DIR="$schema_dir" node "$work/check.cjs" "$work" "$server"
