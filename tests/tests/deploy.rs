//! The deployment under `deploy/` checked as a whole: the Kubernetes manifests
//! (`deploy/k8s/*.yaml`) read into the Kubernetes API types and against each other, the run
//! configuration they carry against psqd's own config parser, the Containerfile, the systemd
//! unit of an actor host, and the walkthrough (`deploy/README.md`) that tells the user which
//! Secrets to create. Every `--flag` any of them passes to a psqd binary must appear in that
//! binary's `--help`, so the binaries of this build are run (`SUB --help` only).
//!
//! Parsing only: no cluster, no container engine, no network. A check that cannot run (a
//! binary missing) fails, it never skips.

use k8s_openapi::Resource;
use k8s_openapi::api::apps::v1::{Deployment, StatefulSet};
use k8s_openapi::api::core::v1::{ConfigMap, Container, PodSpec, Probe, Service, Volume};
use k8s_openapi::apimachinery::pkg::util::intstr::IntOrString;
use serde::Deserialize as _;
use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};

// ---------------------------------------------------------------------------------------------
// The files

const MANIFEST_DIR: &str = "deploy/k8s";
const CONTAINERFILE: &str = "deploy/Containerfile";
const CONTAINER_IGNORE: &str = "deploy/Containerfile.dockerignore";
const UNIT: &str = "deploy/psqd-actor.service";
const README: &str = "deploy/README.md";
const POINT_NAV: &str = "deploy/point-nav.toml";

/// The Secrets and ConfigMaps a pod may take files from.
const TLS_SECRET: &str = "psqd-tls";
const TOKEN_SECRET: &str = "psqd-token";
const CONFIG_MAP: &str = "psqd-config";
const RUN_TOML: &str = "run.toml";

/// The run.toml keys the deployment may set differently from deploy/point-nav.toml.
const NETWORK_KEYS: &[&str] = &[
    "actors",
    "transport",
    "listen",
    "learner_listen",
    "learner_advertise",
    "insecure",
    "metrics_listen",
    "actor_token_file",
    "tls",
];

/// The workspace root.
fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ lies in the workspace")
}

fn read(rel: &str) -> String {
    let path = repo().join(rel);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()))
}

// ---------------------------------------------------------------------------------------------
// The manifests, typed

/// Every object of the manifests, by kind.
#[derive(Debug, Default)]
struct Manifests {
    config_maps: Vec<ConfigMap>,
    services: Vec<Service>,
    stateful_sets: Vec<StatefulSet>,
    deployments: Vec<Deployment>,
}

fn manifests() -> &'static Manifests {
    static M: OnceLock<Manifests> = OnceLock::new();
    M.get_or_init(load_manifests)
}

fn manifest_files() -> Vec<PathBuf> {
    let dir = repo().join(MANIFEST_DIR);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("cannot list {}: {e}", dir.display()))
        .map(|e| e.expect("directory entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "yaml" || x == "yml"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no *.yaml under {}", dir.display());
    files
}

fn load_manifests() -> Manifests {
    let mut m = Manifests::default();
    for file in manifest_files() {
        let text = std::fs::read_to_string(&file).expect("readable manifest");
        let rel = file
            .strip_prefix(repo())
            .unwrap_or(&file)
            .display()
            .to_string();
        for (i, doc) in serde_yaml_ng::Deserializer::from_str(&text).enumerate() {
            let doc = Value::deserialize(doc)
                .unwrap_or_else(|e| panic!("{rel}: document {i} is not YAML: {e}"));
            if doc.is_null() {
                continue; // an empty document, as kubectl skips it
            }
            let kind = doc["kind"]
                .as_str()
                .unwrap_or_else(|| panic!("{rel}: document {i} has no kind"));
            let at = format!("{rel}: document {i} ({kind} {})", doc["metadata"]["name"]);
            match kind {
                "ConfigMap" => m.config_maps.push(typed(&doc, &at)),
                "Service" => m.services.push(typed(&doc, &at)),
                "StatefulSet" => m.stateful_sets.push(typed(&doc, &at)),
                "Deployment" => m.deployments.push(typed(&doc, &at)),
                other => panic!(
                    "{at}: kind {other:?} is not one this test knows (ConfigMap, Service, \
                     StatefulSet, Deployment); teach it the new kind's checks"
                ),
            }
        }
    }
    m
}

/// `doc` as the Kubernetes type `T`: the right apiVersion, every value of the right type, and
/// no field the type lacks. The k8s-openapi types ignore unknown fields when they deserialise,
/// so the object is written back and every path of the document must have survived.
fn typed<T: Resource + DeserializeOwned + Serialize>(doc: &Value, at: &str) -> T {
    assert_eq!(
        doc["apiVersion"].as_str(),
        Some(T::API_VERSION),
        "{at}: apiVersion"
    );
    let obj: T = serde_json::from_value(doc.clone())
        .unwrap_or_else(|e| panic!("{at}: not a valid {}: {e}", T::KIND));
    let back = serde_json::to_value(&obj).expect("a typed object serialises");
    let mut lost = Vec::new();
    not_kept(doc, &back, String::new(), &mut lost);
    assert!(
        lost.is_empty(),
        "{at}: fields that {} {} does not have (misspelt, misplaced, or null): {}",
        T::API_VERSION,
        T::KIND,
        lost.join(", ")
    );
    obj
}

/// The paths of `orig` that `back` does not hold with the same value.
fn not_kept(orig: &Value, back: &Value, path: String, out: &mut Vec<String>) {
    match (orig, back) {
        (Value::Object(a), Value::Object(b)) => {
            for (k, v) in a {
                let p = format!("{path}.{k}");
                match b.get(k) {
                    Some(w) => not_kept(v, w, p, out),
                    None => out.push(p),
                }
            }
        }
        (Value::Array(a), Value::Array(b)) if a.len() == b.len() => {
            for (i, (v, w)) in a.iter().zip(b).enumerate() {
                not_kept(v, w, format!("{path}[{i}]"), out);
            }
        }
        (a, b) if a == b => {}
        (a, b) => out.push(format!("{path} ({a} read back as {b})")),
    }
}

fn name_of(meta: &k8s_openapi::apimachinery::pkg::apis::meta::v1::ObjectMeta) -> &str {
    meta.name.as_deref().unwrap_or("")
}

fn the_stateful_set() -> &'static StatefulSet {
    let m = manifests();
    assert_eq!(
        m.stateful_sets.len(),
        1,
        "one StatefulSet (psqd: the coordinator and its learner)"
    );
    let s = &m.stateful_sets[0];
    assert_eq!(name_of(&s.metadata), "psqd");
    s
}

fn the_actor_deployment() -> &'static Deployment {
    let m = manifests();
    assert_eq!(m.deployments.len(), 1, "one Deployment (psqd-actor)");
    let d = &m.deployments[0];
    assert_eq!(name_of(&d.metadata), "psqd-actor");
    d
}

fn sts_pod() -> &'static PodSpec {
    let spec = the_stateful_set().spec.as_ref().expect("StatefulSet spec");
    spec.template.spec.as_ref().expect("StatefulSet pod spec")
}

fn actor_pod() -> &'static PodSpec {
    let spec = the_actor_deployment()
        .spec
        .as_ref()
        .expect("Deployment spec");
    spec.template.spec.as_ref().expect("Deployment pod spec")
}

fn coordinator_container() -> &'static Container {
    let pod = sts_pod();
    assert_eq!(
        pod.containers
            .iter()
            .map(|c| c.name.as_str())
            .collect::<Vec<_>>(),
        ["coordinator"],
        "the StatefulSet's pod runs one container, the coordinator (the learner is its child)"
    );
    &pod.containers[0]
}

fn actor_container() -> &'static Container {
    let pod = actor_pod();
    assert_eq!(pod.containers.len(), 1, "psqd-actor runs one container");
    &pod.containers[0]
}

/// Every workload's pod template: (what it is, its labels, its spec).
fn pod_templates() -> Vec<(String, BTreeMap<String, String>, &'static PodSpec)> {
    let m = manifests();
    let mut out = Vec::new();
    for s in &m.stateful_sets {
        let spec = s.spec.as_ref().expect("StatefulSet spec");
        out.push((
            format!("StatefulSet {}", name_of(&s.metadata)),
            template_labels(spec.template.metadata.as_ref()),
            spec.template.spec.as_ref().expect("pod spec"),
        ));
    }
    for d in &m.deployments {
        let spec = d.spec.as_ref().expect("Deployment spec");
        out.push((
            format!("Deployment {}", name_of(&d.metadata)),
            template_labels(spec.template.metadata.as_ref()),
            spec.template.spec.as_ref().expect("pod spec"),
        ));
    }
    out
}

fn template_labels(
    meta: Option<&k8s_openapi::apimachinery::pkg::apis::meta::v1::ObjectMeta>,
) -> BTreeMap<String, String> {
    meta.and_then(|m| m.labels.clone()).unwrap_or_default()
}

fn all_containers(pod: &PodSpec) -> impl Iterator<Item = &Container> {
    pod.containers
        .iter()
        .chain(pod.init_containers.iter().flatten())
}

/// The run configuration in the ConfigMap.
fn run_toml_text() -> &'static str {
    let m = manifests();
    let cm = m
        .config_maps
        .iter()
        .find(|c| name_of(&c.metadata) == CONFIG_MAP)
        .unwrap_or_else(|| panic!("no ConfigMap {CONFIG_MAP}"));
    cm.data
        .as_ref()
        .and_then(|d| d.get(RUN_TOML))
        .unwrap_or_else(|| panic!("ConfigMap {CONFIG_MAP} has no key {RUN_TOML}"))
}

fn run_table() -> toml::Table {
    toml::from_str(run_toml_text()).unwrap_or_else(|e| panic!("{CONFIG_MAP} {RUN_TOML}: {e}"))
}

fn run_str(key: &str) -> String {
    let t = run_table();
    let mut v: Option<&toml::Value> = None;
    for (i, part) in key.split('.').enumerate() {
        v = if i == 0 {
            t.get(part)
        } else {
            v.and_then(|v| v.get(part))
        };
    }
    v.and_then(toml::Value::as_str)
        .unwrap_or_else(|| panic!("{CONFIG_MAP} {RUN_TOML}: {key} is not set (as a string)"))
        .to_owned()
}

fn run_addr(key: &str) -> SocketAddr {
    let s = run_str(key);
    s.parse()
        .unwrap_or_else(|e| panic!("{RUN_TOML}: {key} = {s:?} is not an address: {e}"))
}

// ---------------------------------------------------------------------------------------------
// Shell commands: the container scripts, the probes, the unit's ExecStart, the README

/// One psqd binary run with a subcommand, as a command line or script spells it.
#[derive(Debug, Clone)]
struct Invocation {
    /// `coordinator`, `learner` or `actor`.
    bin: String,
    sub: String,
    args: Vec<String>,
    /// Started by `exec` (the shell hands over its pid, and signals reach the binary).
    exec: bool,
    origin: String,
}

impl Invocation {
    /// The flags passed, without values (`--a=b` gives `--a`).
    fn flags(&self) -> Vec<String> {
        self.args
            .iter()
            .filter(|a| a.starts_with("--") && a.len() > 2)
            .map(|a| a.split('=').next().unwrap_or(a).to_owned())
            .collect()
    }

    /// Every value of `flag` (`--flag V` or `--flag=V`).
    fn values(&self, flag: &str) -> Vec<String> {
        let mut out = Vec::new();
        let mut it = self.args.iter().peekable();
        while let Some(a) = it.next() {
            if a == flag {
                if let Some(v) = it.peek() {
                    out.push((*v).clone());
                }
            } else if let Some(v) = a.strip_prefix(&format!("{flag}=")) {
                out.push(v.to_owned());
            }
        }
        out
    }

    fn value(&self, flag: &str) -> String {
        let v = self.values(flag);
        assert_eq!(
            v.len(),
            1,
            "{}: `{} {}` should pass {flag} once, passes {v:?}",
            self.origin,
            self.bin,
            self.sub
        );
        v[0].clone()
    }
}

const PSQD_BINS: &[&str] = &["coordinator", "learner", "actor"];

/// A word's program name, `/usr/local/bin/actor` → `actor`.
fn program(word: &str) -> &str {
    word.rsplit('/').next().unwrap_or(word)
}

/// The simple commands of a shell script, split into words with quotes removed and the
/// variables the script assigned (`NAME=value` alone as a command) expanded; variables it does
/// not assign stay as written (`${CREDENTIALS_DIRECTORY}`).
fn shell_commands(script: &str) -> Vec<Vec<String>> {
    let mut vars: HashMap<String, String> = HashMap::new();
    let mut commands = Vec::new();
    let mut cmd: Vec<String> = Vec::new();
    let mut word = String::new();
    let mut in_word = false;
    let chars: Vec<char> = script.chars().collect();
    let mut i = 0;
    let finish = |cmd: &mut Vec<String>,
                  commands: &mut Vec<Vec<String>>,
                  vars: &mut HashMap<String, String>| {
        if cmd.is_empty() {
            return;
        }
        if cmd.iter().all(|w| is_assignment(w)) {
            for w in cmd.iter() {
                let (k, v) = w.split_once('=').expect("an assignment");
                vars.insert(k.to_owned(), v.to_owned());
            }
        }
        commands.push(std::mem::take(cmd));
    };
    // `$NAME` / `${NAME}` at chars[i] (a '$'): the expansion and the chars it took.
    let expand = |i: usize, vars: &HashMap<String, String>| -> (String, usize) {
        let rest = &chars[i + 1..];
        let (name, taken) = if rest.first() == Some(&'{') {
            let end = rest.iter().position(|&c| c == '}').unwrap_or(rest.len());
            (rest[1..end].iter().collect::<String>(), end + 2)
        } else {
            let n = rest
                .iter()
                .take_while(|c| c.is_ascii_alphanumeric() || **c == '_')
                .count();
            (rest[..n].iter().collect::<String>(), n + 1)
        };
        match vars.get(&name) {
            Some(v) => (v.clone(), taken),
            None => (chars[i..i + taken].iter().collect(), taken),
        }
    };
    while i < chars.len() {
        let c = chars[i];
        match c {
            '\\' if chars.get(i + 1) == Some(&'\n') => i += 2,
            '\\' => {
                if let Some(&n) = chars.get(i + 1) {
                    word.push(n);
                }
                in_word = true;
                i += 2;
            }
            '\'' => {
                let end = chars[i + 1..]
                    .iter()
                    .position(|&c| c == '\'')
                    .map_or(chars.len(), |p| i + 1 + p);
                word.extend(&chars[i + 1..end]);
                in_word = true;
                i = end + 1;
            }
            '"' => {
                i += 1;
                while i < chars.len() && chars[i] != '"' {
                    if chars[i] == '\\' && i + 1 < chars.len() {
                        word.push(chars[i + 1]);
                        i += 2;
                    } else if chars[i] == '$' {
                        let (v, n) = expand(i, &vars);
                        word.push_str(&v);
                        i += n;
                    } else {
                        word.push(chars[i]);
                        i += 1;
                    }
                }
                in_word = true;
                i += 1;
            }
            '$' => {
                let (v, n) = expand(i, &vars);
                word.push_str(&v);
                in_word = true;
                i += n;
            }
            '#' if !in_word => {
                while i < chars.len() && chars[i] != '\n' {
                    i += 1;
                }
            }
            c if c.is_whitespace() || matches!(c, ';' | '&' | '|') => {
                if in_word {
                    cmd.push(std::mem::take(&mut word));
                    in_word = false;
                }
                if c == '\n' || matches!(c, ';' | '&' | '|') {
                    finish(&mut cmd, &mut commands, &mut vars);
                }
                i += 1;
            }
            c => {
                word.push(c);
                in_word = true;
                i += 1;
            }
        }
    }
    if in_word {
        cmd.push(word);
    }
    finish(&mut cmd, &mut commands, &mut vars);
    commands
}

fn is_assignment(w: &str) -> bool {
    w.split_once('=').is_some_and(|(k, _)| {
        !k.is_empty()
            && k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            && !k.starts_with(|c: char| c.is_ascii_digit())
    })
}

/// The psqd invocations among shell commands: in command position (after `exec`, `sudo`,
/// shell keywords and assignments), or after a `--` (`kubectl exec POD -- coordinator …`).
fn invocations(commands: &[Vec<String>], origin: &str) -> Vec<Invocation> {
    let mut out = Vec::new();
    for words in commands {
        let mut start = 0;
        let mut exec = false;
        while let Some(w) = words.get(start) {
            match w.as_str() {
                "exec" => exec = true,
                "if" | "then" | "else" | "elif" | "do" | "while" | "until" | "!" | "sudo"
                | "time" | "{" => {}
                w if is_assignment(w) => {}
                _ => break,
            }
            start += 1;
        }
        let mut starts = vec![(start, exec)];
        if let Some(dd) = words.iter().position(|w| w == "--") {
            starts.push((dd + 1, false));
        }
        for (s, exec) in starts {
            let Some(w) = words.get(s) else { continue };
            if !PSQD_BINS.contains(&program(w)) {
                continue;
            }
            let Some(sub) = words.get(s + 1) else {
                continue;
            };
            if sub.starts_with('-') {
                continue; // `coordinator --help`, `actor --version`
            }
            out.push(Invocation {
                bin: program(w).to_owned(),
                sub: sub.clone(),
                args: words[s + 2..].to_vec(),
                exec,
                origin: origin.to_owned(),
            });
        }
    }
    out
}

/// The psqd invocations of an exec argv: the argv itself, or the script of `sh -c SCRIPT`.
fn argv_invocations(argv: &[String], origin: &str) -> Vec<Invocation> {
    match argv {
        [sh, c, script, ..] if program(sh).ends_with("sh") && c == "-c" => {
            invocations(&shell_commands(script), origin)
        }
        _ => invocations(std::slice::from_ref(&argv.to_vec()), origin),
    }
}

/// A container's command line (command then args).
fn container_argv(c: &Container) -> Vec<String> {
    c.command
        .iter()
        .flatten()
        .chain(c.args.iter().flatten())
        .cloned()
        .collect()
}

/// The shell code blocks of a Markdown file.
fn markdown_shell_blocks(md: &str) -> Vec<String> {
    let mut blocks = Vec::new();
    let mut current: Option<String> = None;
    for line in md.lines() {
        let t = line.trim_start();
        match &mut current {
            None => {
                if let Some(lang) = t.strip_prefix("```")
                    && matches!(lang.trim(), "sh" | "bash" | "shell" | "console")
                {
                    current = Some(String::new());
                }
            }
            Some(block) => {
                if t.starts_with("```") {
                    blocks.push(current.take().expect("in a block"));
                } else {
                    block.push_str(line);
                    block.push('\n');
                }
            }
        }
    }
    blocks
}

fn readme_commands() -> Vec<Vec<String>> {
    markdown_shell_blocks(&read(README))
        .iter()
        .flat_map(|b| shell_commands(b))
        .collect()
}

fn readme_invocations() -> Vec<Invocation> {
    invocations(&readme_commands(), README)
}

/// The Secrets the README tells the user to create (`kubectl create secret generic NAME
/// --from-file=[KEY=]PATH …`): name → key → the file it is made from.
fn readme_secret_sources() -> BTreeMap<String, BTreeMap<String, String>> {
    let mut out: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
    for words in readme_commands() {
        if !words.iter().any(|w| program(w) == "kubectl") {
            continue;
        }
        let Some(at) = words
            .windows(3)
            .position(|w| w[0] == "create" && w[1] == "secret" && w[2] == "generic")
            .map(|p| p + 3)
            .filter(|&at| at < words.len())
        else {
            continue;
        };
        let keys = out.entry(words[at].clone()).or_default();
        let mut it = words[at + 1..].iter();
        while let Some(w) = it.next() {
            let source = if w == "--from-file" || w == "--from-literal" {
                it.next().cloned()
            } else {
                w.strip_prefix("--from-file=")
                    .or_else(|| w.strip_prefix("--from-literal="))
                    .map(str::to_owned)
            };
            if let Some(src) = source {
                let (key, path) = match src.split_once('=') {
                    Some((k, p)) => (k.to_owned(), p.to_owned()),
                    None => (program(&src).to_owned(), src.clone()),
                };
                keys.insert(key, path);
            }
        }
    }
    out
}

/// The Secrets the README creates, with their keys.
fn readme_secrets() -> BTreeMap<String, BTreeSet<String>> {
    readme_secret_sources()
        .into_iter()
        .map(|(name, keys)| (name, keys.into_keys().collect()))
        .collect()
}

// ---------------------------------------------------------------------------------------------
// The binaries' --help

/// The directory holding the workspace's binaries of this build (this test binary lives in
/// its `deps/`), as the end-to-end harness finds them.
fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>")
        .to_owned()
}

/// The long flags `BIN SUB --help` lists; `Err` when the binary has no such subcommand. A
/// binary that is not there fails the test.
fn help_flags(bin: &str, sub: &str) -> Result<BTreeSet<String>, String> {
    /// `(bin, sub)` → its flags.
    type Helps = HashMap<(String, String), BTreeSet<String>>;
    static CACHE: OnceLock<Mutex<Helps>> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    if let Some(f) = cache
        .lock()
        .expect("help cache")
        .get(&(bin.to_owned(), sub.to_owned()))
    {
        return Ok(f.clone());
    }
    let path = bin_dir().join(bin);
    assert!(
        path.is_file(),
        "{} missing: this test runs `{bin} {sub} --help`; build the binaries of this profile \
         first (`cargo build --profile ci --workspace --bins`, or `cargo test --workspace`)",
        path.display()
    );
    let out = Command::new(&path)
        .args([sub, "--help"])
        .output()
        .unwrap_or_else(|e| panic!("running {} {sub} --help: {e}", path.display()));
    if !out.status.success() {
        return Err(format!(
            "`{bin} {sub} --help` failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .next()
                .unwrap_or("")
        ));
    }
    // clap's layout: each option's line starts with it (`  -h, --help`, `      --ca <FILE>`);
    // flags named only inside another option's description do not count.
    let text = String::from_utf8_lossy(&out.stdout);
    let flags: BTreeSet<String> = text
        .lines()
        .map(str::trim_start)
        .filter(|l| l.starts_with('-'))
        .filter_map(|l| {
            let names = l.split("  ").next().unwrap_or(l);
            names
                .split([',', ' '])
                .find_map(|t| t.strip_prefix("--"))
                .map(|t| {
                    let name: String = t
                        .chars()
                        .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                        .collect();
                    format!("--{name}")
                })
        })
        .collect();
    assert!(
        flags.contains("--help"),
        "`{bin} {sub} --help` lists no options in clap's layout:\n{text}"
    );
    cache
        .lock()
        .expect("help cache")
        .insert((bin.to_owned(), sub.to_owned()), flags.clone());
    Ok(flags)
}

/// The flags of `invs` that their binary's `--help` does not list, as messages.
fn unknown_flags(invs: &[Invocation]) -> Vec<String> {
    let mut bad = Vec::new();
    for inv in invs {
        let known = match help_flags(&inv.bin, &inv.sub) {
            Ok(k) => k,
            Err(e) => {
                bad.push(format!("{}: `{} {}`: {e}", inv.origin, inv.bin, inv.sub));
                continue;
            }
        };
        let missing: Vec<String> = inv
            .flags()
            .into_iter()
            .filter(|f| !known.contains(f))
            .collect();
        if !missing.is_empty() {
            bad.push(format!(
                "{}: `{} {}` passes {}, which `{} {} --help` does not list",
                inv.origin,
                inv.bin,
                inv.sub,
                missing.join(", "),
                inv.bin,
                inv.sub
            ));
        }
    }
    bad
}

// ---------------------------------------------------------------------------------------------
// Pod volumes

fn volume<'a>(pod: &'a PodSpec, name: &str) -> Option<&'a Volume> {
    pod.volumes.iter().flatten().find(|v| v.name == name)
}

/// The file names a Secret or ConfigMap volume projects: its items' paths (key → path), or,
/// without items, every key the source has.
fn projected(v: &Volume, source_keys: &BTreeSet<String>) -> BTreeMap<String, String> {
    let items = v
        .secret
        .as_ref()
        .and_then(|s| s.items.clone())
        .or_else(|| v.config_map.as_ref().and_then(|c| c.items.clone()));
    match items {
        Some(items) => items.into_iter().map(|i| (i.path, i.key)).collect(),
        None => source_keys.iter().map(|k| (k.clone(), k.clone())).collect(),
    }
}

/// The key of Secret `secret` behind `path` in container `c` of `pod`: the path must be a file
/// the Secret's volume projects under that volume's mount path. `Err` says why not.
fn secret_key_at(pod: &PodSpec, c: &Container, secret: &str, path: &str) -> Result<String, String> {
    let created = readme_secrets();
    let keys = created
        .get(secret)
        .ok_or_else(|| format!("{README} does not tell the user to create the Secret {secret}"))?;
    for m in c.volume_mounts.iter().flatten() {
        let Some(v) = volume(pod, &m.name) else {
            continue;
        };
        if v.secret.as_ref().and_then(|s| s.secret_name.as_deref()) != Some(secret) {
            continue;
        }
        let Some(file) = path
            .strip_prefix(m.mount_path.trim_end_matches('/'))
            .and_then(|r| r.strip_prefix('/'))
        else {
            continue;
        };
        return match projected(v, keys).get(file) {
            Some(key) if keys.contains(key) => Ok(key.clone()),
            Some(key) => Err(format!(
                "{path} is key {key} of {secret}, which {README} does not create (it creates {keys:?})"
            )),
            None => Err(format!(
                "{path}: {secret}'s volume {} at {} projects no file {file}",
                v.name, m.mount_path
            )),
        };
    }
    Err(format!(
        "{path} lies under no mount of the Secret {secret} in container {}",
        c.name
    ))
}

// ---------------------------------------------------------------------------------------------
// The manifests

#[test]
fn manifests_are_kubernetes_objects_without_unknown_fields() {
    let m = manifests();
    let mut names: Vec<String> = Vec::new();
    let mut push =
        |kind: &str, meta: &k8s_openapi::apimachinery::pkg::apis::meta::v1::ObjectMeta| {
            assert!(
                meta.namespace.is_none(),
                "{kind} {}: the manifests name no namespace (apply with -n)",
                name_of(meta)
            );
            names.push(format!("{kind}/{}", name_of(meta)));
        };
    m.config_maps
        .iter()
        .for_each(|o| push("ConfigMap", &o.metadata));
    m.services.iter().for_each(|o| push("Service", &o.metadata));
    m.stateful_sets
        .iter()
        .for_each(|o| push("StatefulSet", &o.metadata));
    m.deployments
        .iter()
        .for_each(|o| push("Deployment", &o.metadata));
    names.sort();
    assert_eq!(
        names,
        [
            "ConfigMap/psqd-config",
            "Deployment/psqd-actor",
            "Service/psqd",
            "Service/psqd-coordinator",
            "Service/psqd-learner",
            "StatefulSet/psqd",
        ]
    );
}

#[test]
fn the_stateful_set_runs_one_coordinator_on_a_volume() {
    let sts = the_stateful_set();
    let spec = sts.spec.as_ref().expect("spec");
    assert_eq!(spec.replicas, Some(1), "one run, one learner");
    assert_eq!(spec.service_name.as_deref(), Some("psqd"));
    let headless = manifests()
        .services
        .iter()
        .find(|s| name_of(&s.metadata) == "psqd")
        .expect("the StatefulSet's Service psqd");
    assert_eq!(
        headless.spec.as_ref().and_then(|s| s.cluster_ip.as_deref()),
        Some("None"),
        "Service psqd is headless"
    );
    let c = coordinator_container();
    let claims: Vec<&str> = spec
        .volume_claim_templates
        .iter()
        .flatten()
        .map(|p| name_of(&p.metadata))
        .collect();
    assert_eq!(
        claims.len(),
        1,
        "one volume claim template, the run directory's"
    );
    let run_mount = c
        .volume_mounts
        .iter()
        .flatten()
        .find(|m| m.name == claims[0])
        .expect("the claim is mounted");
    assert_eq!(run_mount.mount_path, "/var/lib/psqd");
    assert_ne!(run_mount.read_only, Some(true));

    // The fsGroup makes the claim writable; `Always` (the default) would add group rw to
    // every file of the run directory on each mount, and `up --resume` refuses a token file
    // that others than its owner may read.
    let psc = sts_pod()
        .security_context
        .as_ref()
        .expect("pod securityContext");
    assert!(
        psc.fs_group.is_some(),
        "an fsGroup, so that the volume is writable"
    );
    assert_eq!(
        psc.fs_group_change_policy.as_deref(),
        Some("OnRootMismatch"),
        "fsGroupChangePolicy: the default (Always) adds group rw to every file of the run \
         directory, its tokens included, on every mount"
    );
}

#[test]
fn every_workload_runs_one_image_unprivileged_within_bounds() {
    let mut images = BTreeSet::new();
    for (what, _, pod) in pod_templates() {
        let psc = pod.security_context.as_ref();
        assert_eq!(
            psc.and_then(|s| s.run_as_non_root),
            Some(true),
            "{what}: runAsNonRoot"
        );
        let uid = psc.and_then(|s| s.run_as_user).unwrap_or(0);
        assert!(uid > 0, "{what}: runAsUser names a non-root uid");
        assert_eq!(
            Some(uid),
            image_uid(),
            "{what}: runAsUser is the image's user ({CONTAINERFILE})"
        );
        assert_eq!(
            pod.automount_service_account_token,
            Some(false),
            "{what}: psqd talks to no Kubernetes API"
        );
        for c in all_containers(pod) {
            let at = format!("{what} container {}", c.name);
            images.insert(c.image.clone().unwrap_or_else(|| panic!("{at}: no image")));
            let sc = c
                .security_context
                .as_ref()
                .unwrap_or_else(|| panic!("{at}: no securityContext"));
            assert_eq!(
                sc.read_only_root_filesystem,
                Some(true),
                "{at}: readOnlyRootFilesystem"
            );
            assert_eq!(
                sc.allow_privilege_escalation,
                Some(false),
                "{at}: allowPrivilegeEscalation"
            );
            assert_eq!(
                sc.capabilities.as_ref().and_then(|c| c.drop.clone()),
                Some(vec!["ALL".to_owned()]),
                "{at}: capabilities drop ALL"
            );
            let r = c
                .resources
                .as_ref()
                .unwrap_or_else(|| panic!("{at}: no resources"));
            let get = |m: &Option<
                BTreeMap<String, k8s_openapi::apimachinery::pkg::api::resource::Quantity>,
            >,
                       k: &str,
                       which: &str| {
                m.as_ref()
                    .and_then(|m| m.get(k))
                    .map(|q| q.0.clone())
                    .unwrap_or_else(|| panic!("{at}: no {which}.{k}"))
            };
            let (req_cpu, lim_cpu) = (
                cpu(&get(&r.requests, "cpu", "requests")),
                cpu(&get(&r.limits, "cpu", "limits")),
            );
            let (req_mem, lim_mem) = (
                bytes(&get(&r.requests, "memory", "requests")),
                bytes(&get(&r.limits, "memory", "limits")),
            );
            assert!(
                req_cpu <= lim_cpu && req_mem <= lim_mem,
                "{at}: requests within limits"
            );
            assert!(
                (0.1..=2.0).contains(&lim_cpu),
                "{at}: a CPU limit of {lim_cpu} cores (the deployment is sized for 1–2 cores)"
            );
            assert!(
                ((64 << 20)..=(8 << 30)).contains(&lim_mem),
                "{at}: a memory limit of {lim_mem} bytes"
            );
        }
    }
    assert_eq!(images.len(), 1, "one image in every workload: {images:?}");
    let image = images.pop_first().expect("one");
    let tag = image.rsplit_once(':').map(|(_, t)| t);
    assert_eq!(
        tag,
        Some(env!("CARGO_PKG_VERSION")),
        "the image {image} is tagged with the workspace's version"
    );
    let readme = read(README);
    assert!(
        readme.contains(&format!("-t {image}")),
        "{README} builds the image the manifests run ({image}) with `-t {image}`"
    );
}

/// `"500m"` or `"2"` cores.
fn cpu(q: &str) -> f64 {
    match q.strip_suffix('m') {
        Some(m) => m.parse::<f64>().expect("millicores") / 1000.0,
        None => q.parse().unwrap_or_else(|_| panic!("cpu quantity {q:?}")),
    }
}

/// `"512Mi"`, `"2Gi"` in bytes.
fn bytes(q: &str) -> u64 {
    for (suffix, unit) in [("Ki", 1u64 << 10), ("Mi", 1 << 20), ("Gi", 1 << 30)] {
        if let Some(n) = q.strip_suffix(suffix) {
            return n.parse::<u64>().expect("a whole number") * unit;
        }
    }
    q.parse()
        .unwrap_or_else(|_| panic!("memory quantity {q:?} (use Ki, Mi or Gi)"))
}

#[test]
fn container_ports_are_the_run_config_listen_ports() {
    let c = coordinator_container();
    let ports: BTreeSet<i32> = c.ports.iter().flatten().map(|p| p.container_port).collect();
    let mut want = BTreeSet::new();
    for key in ["listen", "learner_listen", "metrics_listen"] {
        let addr = run_addr(key);
        assert!(
            addr.ip().is_unspecified(),
            "{RUN_TOML}: {key} = {addr} must bind every interface: a Service reaches the pod's IP, \
             never its loopback"
        );
        want.insert(i32::from(addr.port()));
    }
    assert_eq!(
        ports, want,
        "the coordinator container's ports are listen, learner_listen and metrics_listen of {RUN_TOML}"
    );
    assert!(
        actor_container().ports.as_ref().is_none_or(Vec::is_empty),
        "an actor serves nothing"
    );
}

/// The Service named `host` and the container port its `port` reaches, or why not.
fn service_target(host: &str, port: u16) -> i32 {
    let svc = manifests()
        .services
        .iter()
        .find(|s| name_of(&s.metadata) == host)
        .unwrap_or_else(|| panic!("no Service {host}"));
    let sp = svc
        .spec
        .as_ref()
        .and_then(|s| s.ports.as_ref())
        .and_then(|ps| ps.iter().find(|p| p.port == i32::from(port)))
        .unwrap_or_else(|| panic!("Service {host} has no port {port}"));
    resolve_target(coordinator_container(), sp.target_port.as_ref(), sp.port)
        .unwrap_or_else(|e| panic!("Service {host} port {port}: {e}"))
}

fn resolve_target(c: &Container, target: Option<&IntOrString>, port: i32) -> Result<i32, String> {
    let ports = c.ports.iter().flatten();
    match target {
        None => ports
            .clone()
            .find(|p| p.container_port == port)
            .map(|p| p.container_port),
        Some(IntOrString::Int(n)) => ports
            .clone()
            .find(|p| p.container_port == *n)
            .map(|p| p.container_port),
        Some(IntOrString::String(name)) => ports
            .clone()
            .find(|p| p.name.as_deref() == Some(name))
            .map(|p| p.container_port),
    }
    .ok_or_else(|| {
        format!(
            "targets {target:?}, which container {} does not expose",
            c.name
        )
    })
}

#[test]
fn services_select_a_pod_and_target_ports_it_exposes() {
    let pods = pod_templates();
    for (what, labels, _) in &pods {
        let selector = if what.starts_with("StatefulSet") {
            the_stateful_set().spec.as_ref().map(|s| &s.selector)
        } else {
            the_actor_deployment().spec.as_ref().map(|s| &s.selector)
        };
        let sel = selector
            .and_then(|s| s.match_labels.clone())
            .unwrap_or_default();
        assert!(!sel.is_empty(), "{what}: a matchLabels selector");
        assert!(
            sel.iter().all(|(k, v)| labels.get(k) == Some(v)),
            "{what}: its selector {sel:?} matches its own pod labels {labels:?}"
        );
    }
    for svc in &manifests().services {
        let name = name_of(&svc.metadata);
        let spec = svc.spec.as_ref().expect("Service spec");
        let sel = spec.selector.clone().unwrap_or_default();
        assert!(!sel.is_empty(), "Service {name}: a selector");
        let selected: Vec<&(String, BTreeMap<String, String>, &PodSpec)> = pods
            .iter()
            .filter(|(_, labels, _)| sel.iter().all(|(k, v)| labels.get(k) == Some(v)))
            .collect();
        assert_eq!(
            selected.iter().map(|s| s.0.as_str()).collect::<Vec<_>>(),
            ["StatefulSet psqd"],
            "Service {name} selects the coordinator's pod, and only it"
        );
        let pod = selected[0].2;
        for p in spec.ports.iter().flatten() {
            let ok = pod
                .containers
                .iter()
                .any(|c| resolve_target(c, p.target_port.as_ref(), p.port).is_ok());
            assert!(
                ok,
                "Service {name} port {}: targets {:?}, which no container of the pod exposes",
                p.port, p.target_port
            );
        }
    }
}

#[test]
fn actors_reach_the_coordinator_and_the_learner_through_services() {
    let invs = argv_invocations(&container_argv(actor_container()), "Deployment psqd-actor");
    assert_eq!(invs.len(), 1, "the actor container runs `actor run`");
    let run = &invs[0];
    assert_eq!((run.bin.as_str(), run.sub.as_str()), ("actor", "run"));
    let coordinator = run.value("--coordinator");
    let (host, port) = coordinator
        .rsplit_once(':')
        .unwrap_or_else(|| panic!("--coordinator {coordinator}: HOST:PORT"));
    let port: u16 = port.parse().expect("a port");
    assert_eq!(
        service_target(host, port),
        i32::from(run_addr("listen").port()),
        "--coordinator {coordinator} reaches the coordinator's listen port"
    );
    let advertise = run_str("learner_advertise");
    let (host, port) = advertise
        .rsplit_once(':')
        .unwrap_or_else(|| panic!("learner_advertise {advertise}: HOST:PORT (a fixed port)"));
    assert_eq!(
        service_target(host, port.parse().expect("a port")),
        i32::from(run_addr("learner_listen").port()),
        "learner_advertise {advertise} reaches the learner's learner_listen port"
    );
}

#[test]
fn volumes_take_only_the_three_sources_and_keys_the_readme_creates() {
    let created = readme_secrets();
    for secret in [TLS_SECRET, TOKEN_SECRET] {
        assert!(
            created.contains_key(secret),
            "{README} tells the user to create the Secret {secret} (kubectl create secret \
             generic): it creates {created:?}"
        );
    }
    let m = manifests();
    let config_keys: BTreeSet<String> = m
        .config_maps
        .iter()
        .find(|c| name_of(&c.metadata) == CONFIG_MAP)
        .and_then(|c| c.data.as_ref())
        .map(|d| d.keys().cloned().collect())
        .unwrap_or_default();
    let claims: BTreeSet<String> = the_stateful_set()
        .spec
        .iter()
        .flat_map(|s| s.volume_claim_templates.iter().flatten())
        .map(|p| name_of(&p.metadata).to_owned())
        .collect();
    for (what, _, pod) in pod_templates() {
        for v in pod.volumes.iter().flatten() {
            let at = format!("{what} volume {}", v.name);
            if let Some(s) = &v.secret {
                let name = s.secret_name.as_deref().unwrap_or("");
                assert!(
                    [TLS_SECRET, TOKEN_SECRET].contains(&name),
                    "{at}: Secret {name:?} is neither {TLS_SECRET} nor {TOKEN_SECRET}"
                );
                assert_eq!(s.default_mode, Some(0o400), "{at}: defaultMode 0400 (256)");
                let keys = &created[name];
                for item in s.items.iter().flatten() {
                    assert!(
                        keys.contains(&item.key),
                        "{at}: key {} of {name}, which {README} does not create ({keys:?})",
                        item.key
                    );
                }
            } else if let Some(cm) = &v.config_map {
                assert_eq!(cm.name, CONFIG_MAP, "{at}: ConfigMap");
                for item in cm.items.iter().flatten() {
                    assert!(
                        config_keys.contains(&item.key),
                        "{at}: key {} of {CONFIG_MAP}",
                        item.key
                    );
                }
            } else {
                assert!(
                    v.empty_dir.is_some(),
                    "{at}: a Secret, the ConfigMap {CONFIG_MAP} or an emptyDir; nothing else"
                );
            }
        }
        for c in all_containers(pod) {
            for mnt in c.volume_mounts.iter().flatten() {
                let at = format!("{what} container {} mount {}", c.name, mnt.name);
                match volume(pod, &mnt.name) {
                    Some(v) if v.secret.is_some() || v.config_map.is_some() => {
                        assert_eq!(mnt.read_only, Some(true), "{at}: readOnly");
                    }
                    Some(_) => {}
                    None => assert!(
                        what.starts_with("StatefulSet") && claims.contains(&mnt.name),
                        "{at}: no such volume"
                    ),
                }
            }
        }
    }
    // An actor holds the CA and the token, never the server's key.
    let actor = actor_pod();
    for v in actor.volumes.iter().flatten() {
        if let Some(s) = &v.secret
            && s.secret_name.as_deref() == Some(TLS_SECRET)
        {
            let keys: Vec<&str> = s.items.iter().flatten().map(|i| i.key.as_str()).collect();
            assert_eq!(
                keys,
                ["ca.pem"],
                "psqd-actor mounts only ca.pem of {TLS_SECRET}"
            );
        }
    }
}

#[test]
fn run_toml_is_point_nav_with_only_the_network_keys_changed() {
    let mut ours = run_table();
    let mut base: toml::Table = toml::from_str(&read(POINT_NAV)).expect("point-nav.toml");
    assert_eq!(ours.get("transport").and_then(|v| v.as_str()), Some("grpc"));
    assert_eq!(
        ours.get("actors").and_then(|v| v.as_integer()),
        Some(0),
        "actors = 0: the actors are pods of their own and bare hosts"
    );
    assert_eq!(ours.get("insecure").and_then(|v| v.as_bool()), Some(false));
    for k in NETWORK_KEYS {
        ours.remove(*k);
        base.remove(*k);
    }
    let (a, b) = (
        toml::to_string(&ours).unwrap(),
        toml::to_string(&base).unwrap(),
    );
    assert!(
        ours == base,
        "{RUN_TOML} differs from {POINT_NAV} beyond {NETWORK_KEYS:?}:\n--- {RUN_TOML}\n{a}\n--- {POINT_NAV}\n{b}"
    );
}

#[test]
fn run_toml_validates_with_the_coordinators_parser() {
    if let Err(e) = psqd_run::RunConfig::from_toml(run_toml_text(), &[]) {
        panic!("{CONFIG_MAP} {RUN_TOML} does not validate: {e}");
    }
}

#[test]
fn run_toml_files_lie_in_the_mounted_secrets() {
    let (pod, c) = (sts_pod(), coordinator_container());
    for (key, secret, want) in [
        ("tls.cert", TLS_SECRET, "server.pem"),
        ("tls.key", TLS_SECRET, "server.key"),
        ("tls.ca", TLS_SECRET, "ca.pem"),
        ("actor_token_file", TOKEN_SECRET, "token"),
    ] {
        let path = run_str(key);
        match secret_key_at(pod, c, secret, &path) {
            Ok(k) => assert_eq!(k, want, "{RUN_TOML}: {key} = {path:?} is {secret}'s {want}"),
            Err(e) => panic!("{RUN_TOML}: {key} = {path:?}: {e}"),
        }
    }
}

#[test]
fn the_container_script_starts_or_resumes_the_run_on_its_volume() {
    let c = coordinator_container();
    let argv = container_argv(c);
    let invs = argv_invocations(&argv, "StatefulSet psqd");
    let ups: Vec<&Invocation> = invs
        .iter()
        .filter(|i| i.bin == "coordinator" && i.sub == "up")
        .collect();
    assert_eq!(
        invs.len(),
        ups.len(),
        "the container runs `coordinator up` only: {invs:?}"
    );
    for u in &ups {
        assert!(
            u.exec,
            "`coordinator up {}` is exec'd, so SIGTERM reaches it",
            u.args.join(" ")
        );
    }
    let fresh: Vec<&&Invocation> = ups
        .iter()
        .filter(|u| !u.values("--config").is_empty())
        .collect();
    let resume: Vec<&&Invocation> = ups
        .iter()
        .filter(|u| !u.values("--resume").is_empty())
        .collect();
    assert_eq!(
        (fresh.len(), resume.len(), ups.len()),
        (1, 1, 2),
        "one fresh `up`, one `up --resume`"
    );
    let run_dir = fresh[0].value("--run-dir");
    assert_eq!(
        resume[0].value("--resume"),
        run_dir,
        "the resume continues the fresh run's directory"
    );
    assert!(resume[0].values("--run-dir").is_empty() && resume[0].values("--config").is_empty());

    let run_mount = c
        .volume_mounts
        .iter()
        .flatten()
        .find(|m| m.mount_path == "/var/lib/psqd")
        .expect("the run volume");
    assert!(
        run_dir.starts_with(&format!("{}/", run_mount.mount_path)),
        "--run-dir {run_dir} lies on the claim mounted at {}",
        run_mount.mount_path
    );
    // The script decides by RUN_DIR/run_state.json, which a fresh `up` refuses.
    let state = format!("{run_dir}/run_state.json");
    let Some(script) = argv.get(2) else {
        panic!("the container's command is /bin/sh -c SCRIPT: {argv:?}")
    };
    let words: Vec<String> = shell_commands(script).concat();
    assert!(
        words.contains(&state),
        "the script tests {state} to choose between a fresh run and --resume"
    );

    // --config is run.toml of the ConfigMap, where it is mounted.
    let config = fresh[0].value("--config");
    let pod = sts_pod();
    let found = c.volume_mounts.iter().flatten().any(|m| {
        volume(pod, &m.name)
            .and_then(|v| v.config_map.as_ref().map(|_| v))
            .is_some_and(|v| {
                config
                    .strip_prefix(&format!("{}/", m.mount_path.trim_end_matches('/')))
                    .is_some_and(|file| {
                        projected(v, &BTreeSet::from([RUN_TOML.to_owned()])).get(file)
                            == Some(&RUN_TOML.to_owned())
                    })
            })
    });
    assert!(
        found,
        "--config {config} is {CONFIG_MAP}'s {RUN_TOML} where it is mounted"
    );
}

#[test]
fn probes_ask_coordinator_health_on_a_container_port() {
    let (pod, c) = (sts_pod(), coordinator_container());
    let ports: BTreeSet<i32> = c.ports.iter().flatten().map(|p| p.container_port).collect();
    let listen = i32::from(run_addr("listen").port());
    let learner = i32::from(run_addr("learner_listen").port());
    let probes: Vec<(&str, Option<&Probe>)> = vec![
        ("readinessProbe", c.readiness_probe.as_ref()),
        ("livenessProbe", c.liveness_probe.as_ref()),
        ("startupProbe", c.startup_probe.as_ref()),
    ];
    assert!(c.readiness_probe.is_some() && c.liveness_probe.is_some());
    for (which, probe) in probes {
        let Some(probe) = probe else { continue };
        let at = format!("StatefulSet psqd {which}");
        let argv = probe
            .exec
            .as_ref()
            .and_then(|e| e.command.clone())
            .unwrap_or_else(|| panic!("{at}: an exec probe (Kubernetes' grpc probe has no TLS)"));
        let invs = argv_invocations(&argv, &at);
        assert_eq!(
            invs.len(),
            1,
            "{at}: runs `coordinator health` once: {argv:?}"
        );
        let h = &invs[0];
        assert_eq!(
            (h.bin.as_str(), h.sub.as_str()),
            ("coordinator", "health"),
            "{at}"
        );
        let addr = h.value("--addr");
        let (host, port) = addr.rsplit_once(':').expect("--addr HOST:PORT");
        assert!(
            ["127.0.0.1", "localhost", "[::1]"].contains(&host),
            "{at}: asks its own pod over loopback, not {host}"
        );
        let port: i32 = port.parse().expect("a port");
        assert!(
            ports.contains(&port),
            "{at}: port {port} is not a container port ({ports:?})"
        );
        let service = h.value("--service");
        let want = if port == listen {
            "psqd.v1.Coordinator"
        } else if port == learner {
            "psqd.v1.Learner"
        } else {
            panic!("{at}: port {port} is neither the coordinator's nor the learner's")
        };
        assert_eq!(service, want, "{at}: --service of port {port}");
        let ca = h.value("--ca");
        assert_eq!(
            secret_key_at(pod, c, TLS_SECRET, &ca).unwrap_or_else(|e| panic!("{at}: --ca: {e}")),
            "ca.pem",
            "{at}: --ca"
        );
    }
}

#[test]
fn the_actor_pod_passes_its_mounted_token_and_ca() {
    let (pod, c) = (actor_pod(), actor_container());
    let invs = argv_invocations(&container_argv(c), "Deployment psqd-actor");
    let run = &invs[0];
    for (flag, secret, want) in [
        ("--token-file", TOKEN_SECRET, "token"),
        ("--ca", TLS_SECRET, "ca.pem"),
    ] {
        let path = run.value(flag);
        assert_eq!(
            secret_key_at(pod, c, secret, &path)
                .unwrap_or_else(|e| panic!("psqd-actor {flag}: {e}")),
            want
        );
    }
    assert!(
        run.values("--token").is_empty(),
        "the token comes from a file, not the command line"
    );
}

#[test]
fn every_flag_is_one_the_binaries_take() {
    let mut invs = Vec::new();
    for (what, _, pod) in pod_templates() {
        for c in all_containers(pod) {
            let at = format!("{what} container {}", c.name);
            invs.extend(argv_invocations(&container_argv(c), &at));
            for (which, p) in [
                ("readinessProbe", &c.readiness_probe),
                ("livenessProbe", &c.liveness_probe),
                ("startupProbe", &c.startup_probe),
            ] {
                if let Some(argv) = p
                    .as_ref()
                    .and_then(|p| p.exec.as_ref())
                    .and_then(|e| e.command.clone())
                {
                    invs.extend(argv_invocations(&argv, &format!("{at} {which}")));
                }
            }
        }
    }
    invs.push(unit_exec_start());
    invs.extend(readme_invocations());
    let subs: BTreeSet<(String, String)> = invs
        .iter()
        .map(|i| (i.bin.clone(), i.sub.clone()))
        .collect();
    for needed in [
        ("coordinator", "up"),
        ("coordinator", "health"),
        ("actor", "run"),
    ] {
        assert!(
            subs.contains(&(needed.0.to_owned(), needed.1.to_owned())),
            "no `{} {}` found to check (the parsing missed it?)",
            needed.0,
            needed.1
        );
    }
    let bad = unknown_flags(&invs);
    assert!(
        bad.is_empty(),
        "flags the binaries do not take:\n{}",
        bad.join("\n")
    );
}

#[test]
fn the_readme_certificate_names_the_hosts_actors_dial() {
    let invs = readme_invocations();
    let certs: Vec<&Invocation> = invs
        .iter()
        .filter(|i| i.bin == "coordinator" && i.sub == "certs")
        .collect();
    assert!(
        !certs.is_empty(),
        "{README} makes the certificates with `coordinator certs`"
    );
    let hosts: BTreeSet<String> = certs.iter().flat_map(|i| i.values("--host")).collect();
    let run = &argv_invocations(&container_argv(actor_container()), "psqd-actor")[0];
    let coordinator = run.value("--coordinator");
    let advertise = run_str("learner_advertise");
    for (what, addr) in [
        ("actor run --coordinator", coordinator),
        ("learner_advertise", advertise),
    ] {
        let host = addr
            .rsplit_once(':')
            .map_or(addr.as_str(), |(h, _)| h)
            .to_owned();
        assert!(
            hosts.contains(&host),
            "{README}'s `coordinator certs` names {hosts:?}, not {host} ({what}), so TLS to it fails"
        );
    }
    // The Secrets are made from the files `coordinator certs` and `coordinator token` wrote.
    let sources = readme_secret_sources();
    let out = certs[0].value("--out");
    for key in ["ca.pem", "server.pem", "server.key"] {
        assert_eq!(
            sources[TLS_SECRET].get(key),
            Some(&format!("{out}/{key}")),
            "{README}: {TLS_SECRET}'s {key} is the one `coordinator certs --out {out}` wrote"
        );
    }
    let token: Vec<&Invocation> = invs
        .iter()
        .filter(|i| i.bin == "coordinator" && i.sub == "token")
        .collect();
    assert_eq!(
        token.len(),
        1,
        "{README} makes the actors' token with `coordinator token`, once"
    );
    assert_eq!(
        sources[TOKEN_SECRET].get("token"),
        Some(&token[0].value("--out")),
        "{README}: {TOKEN_SECRET}'s token is the file `coordinator token --out` wrote"
    );
}

#[test]
fn the_readme_names_only_files_that_exist() {
    let readme = read(README);
    let mut missing = Vec::new();
    let starts = ["deploy/", "docs/", "tests/"]
        .iter()
        .flat_map(|p| readme.match_indices(p).map(|(i, _)| i))
        .collect::<BTreeSet<usize>>();
    for i in starts {
        if i > 0 && !readme[..i].ends_with(|c: char| c.is_whitespace() || "`(=[".contains(c)) {
            continue;
        }
        let path: String = readme[i..]
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || "/._-".contains(*c))
            .collect();
        let path = path.trim_end_matches(['.', '/']);
        if !repo().join(path).exists() {
            missing.push(path.to_owned());
        }
    }
    assert!(
        missing.is_empty(),
        "{README} names files that do not exist: {missing:?}"
    );
}

// ---------------------------------------------------------------------------------------------
// The Containerfile

/// The logical lines of a file whose lines continue with a trailing `\`: blank lines and
/// comments (lines starting with one of `comments`, also inside a continued line) left out.
fn logical_lines(text: &str, comments: &[char]) -> Vec<String> {
    let mut out = Vec::new();
    let mut pending = String::new();
    for line in text.lines() {
        let t = line.trim();
        if t.starts_with(comments) || pending.is_empty() && t.is_empty() {
            continue;
        }
        if let Some(head) = t.strip_suffix('\\') {
            pending.push_str(head);
            pending.push(' ');
            continue;
        }
        pending.push_str(t);
        out.push(std::mem::take(&mut pending));
    }
    out
}

/// Its instructions, continuation lines joined: (stage index, INSTRUCTION, arguments).
fn containerfile() -> Vec<(usize, String, String)> {
    let mut out = Vec::new();
    let mut stage = 0usize;
    for full in logical_lines(&read(CONTAINERFILE), &['#']) {
        let (ins, args) = full.split_once(char::is_whitespace).unwrap_or((&full, ""));
        let ins = ins.to_ascii_uppercase();
        if ins == "FROM" {
            stage += 1;
        }
        out.push((stage, ins, args.trim().to_owned()));
    }
    out
}

/// The uid the image's last stage runs as, when numeric.
fn image_uid() -> Option<i64> {
    let ins = containerfile();
    let last = ins.iter().map(|i| i.0).max()?;
    ins.iter()
        .rev()
        .find(|(s, i, _)| *s == last && i == "USER")
        .and_then(|(_, _, a)| a.split(':').next()?.parse().ok())
}

#[test]
fn the_containerfile_builds_the_three_binaries_into_an_unprivileged_image() {
    let ins = containerfile();
    let last = ins.iter().map(|i| i.0).max().expect("a FROM");
    assert!(
        last >= 2,
        "{CONTAINERFILE}: multi-stage (a build stage, then the runtime)"
    );
    // The builder's Rust is at least the workspace's rust-version.
    let ws: toml::Table = toml::from_str(&read("Cargo.toml")).expect("Cargo.toml");
    let msrv = ws["workspace"]["package"]["rust-version"]
        .as_str()
        .expect("workspace rust-version")
        .to_owned();
    let version = |s: &str| -> Vec<u32> { s.split('.').map(|p| p.parse().unwrap_or(0)).collect() };
    let rust_from = ins
        .iter()
        .find(|(_, i, a)| {
            i == "FROM" && program(a.split_whitespace().next().unwrap_or("")).starts_with("rust:")
        })
        .unwrap_or_else(|| panic!("{CONTAINERFILE}: a stage FROM a rust image"));
    let image = rust_from.2.split_whitespace().next().expect("image");
    let tag = program(image).trim_start_matches("rust:");
    let tag_version: String = tag
        .chars()
        .take_while(|c| c.is_ascii_digit() || *c == '.')
        .collect();
    assert!(
        version(&tag_version) >= version(&msrv),
        "{CONTAINERFILE}: {image} is older than the workspace's rust-version {msrv}"
    );
    let build_stage = rust_from.0;
    assert!(
        ins.iter().any(|(s, i, a)| *s == build_stage
            && i == "RUN"
            && a.contains("cargo build --release --locked --bins")),
        "{CONTAINERFILE}: the build stage runs `cargo build --release --locked --bins`"
    );
    let (from, _) = ins
        .iter()
        .find(|(s, i, _)| *s == last && i == "FROM")
        .map(|(_, _, a)| (a.clone(), ()))
        .expect("the last FROM");
    assert!(
        from.contains("debian") && from.contains("slim"),
        "{CONTAINERFILE}: runs on Debian slim, not {from}"
    );
    let mut copied = BTreeSet::new();
    for (_, _, a) in ins.iter().filter(|(s, i, _)| *s == last && i == "COPY") {
        let words: Vec<&str> = a
            .split_whitespace()
            .filter(|w| !w.starts_with("--"))
            .collect();
        let Some((dest, sources)) = words.split_last() else {
            continue;
        };
        for src in sources {
            let name = program(src);
            let target = if dest.ends_with('/') {
                format!("{dest}{name}")
            } else {
                (*dest).to_owned()
            };
            if target.starts_with("/usr/local/bin/") {
                copied.insert(program(&target).to_owned());
            }
        }
    }
    for bin in PSQD_BINS {
        assert!(
            copied.contains(*bin),
            "{CONTAINERFILE}: copies {bin} into /usr/local/bin (copies {copied:?})"
        );
    }
    let user = ins
        .iter()
        .rev()
        .find(|(s, i, _)| *s == last && i == "USER")
        .map(|(_, _, a)| a.clone())
        .unwrap_or_else(|| {
            panic!("{CONTAINERFILE}: the image names a USER (else it runs as root)")
        });
    let name = user.split(':').next().unwrap_or("");
    assert!(
        name != "root" && name != "0" && !name.is_empty(),
        "{CONTAINERFILE}: USER {user} is root"
    );
    assert!(
        image_uid().is_some(),
        "{CONTAINERFILE}: USER {user} is numeric, so that Kubernetes' runAsNonRoot can check it"
    );
    let ignore = read(CONTAINER_IGNORE);
    assert!(
        ignore
            .lines()
            .any(|l| l.trim().trim_matches('/') == "target"),
        "{CONTAINER_IGNORE} keeps target/ out of the build context"
    );
}

// ---------------------------------------------------------------------------------------------
// The systemd unit

/// `[Section]` → key → values (a key may repeat).
fn unit() -> BTreeMap<String, BTreeMap<String, Vec<String>>> {
    let mut out: BTreeMap<String, BTreeMap<String, Vec<String>>> = BTreeMap::new();
    let mut section = String::new();
    for full in logical_lines(&read(UNIT), &['#', ';']) {
        if let Some(s) = full.strip_prefix('[').and_then(|s| s.strip_suffix(']')) {
            section = s.to_owned();
            continue;
        }
        let (k, v) = full
            .split_once('=')
            .unwrap_or_else(|| panic!("{UNIT}: not KEY=VALUE: {full}"));
        out.entry(section.clone())
            .or_default()
            .entry(k.trim().to_owned())
            .or_default()
            .push(v.trim().to_owned());
    }
    out
}

fn unit_value(
    u: &BTreeMap<String, BTreeMap<String, Vec<String>>>,
    section: &str,
    key: &str,
) -> String {
    u.get(section)
        .and_then(|s| s.get(key))
        .and_then(|v| v.last())
        .cloned()
        .unwrap_or_else(|| panic!("{UNIT}: [{section}] has no {key}="))
}

fn unit_exec_start() -> Invocation {
    let u = unit();
    let line = unit_value(&u, "Service", "ExecStart");
    let line = line.trim_start_matches(['-', '@', '+', '!', ':']);
    let invs = invocations(&shell_commands(line), UNIT);
    assert_eq!(invs.len(), 1, "{UNIT}: ExecStart runs `actor run`: {line}");
    let inv = invs[0].clone();
    assert_eq!(
        (inv.bin.as_str(), inv.sub.as_str()),
        ("actor", "run"),
        "{UNIT}: ExecStart"
    );
    inv
}

#[test]
fn the_actor_unit_restarts_hardened_with_its_credentials() {
    let u = unit();
    let v = |k: &str| unit_value(&u, "Service", k);
    assert_eq!(v("Restart"), "always");
    let delay = v("RestartSec");
    assert!(
        delay
            .trim_end_matches('s')
            .parse::<f64>()
            .is_ok_and(|d| d > 0.0),
        "RestartSec={delay}: a delay between restarts"
    );
    assert_eq!(
        unit_value(&u, "Unit", "StartLimitIntervalSec"),
        "0",
        "no start limit: Restart=always keeps trying"
    );
    for (k, want) in [
        ("DynamicUser", "yes"),
        ("NoNewPrivileges", "yes"),
        ("ProtectSystem", "strict"),
    ] {
        assert_eq!(v(k), want, "{UNIT}: {k}");
    }
    let exec = unit_exec_start();
    let exe = unit_value(&u, "Service", "ExecStart");
    assert!(
        exe.starts_with("/usr/local/bin/actor "),
        "{UNIT}: ExecStart starts /usr/local/bin/actor"
    );
    // --token-file and --ca are credentials the unit loads from /etc/psqd/ (DynamicUser's
    // user could not read root's files there).
    let creds: BTreeMap<String, String> = u["Service"]
        .get("LoadCredential")
        .into_iter()
        .flatten()
        .map(|c| {
            let (id, src) = c
                .split_once(':')
                .unwrap_or_else(|| panic!("LoadCredential={c}: ID:PATH"));
            (id.to_owned(), src.to_owned())
        })
        .collect();
    let readme = read(README);
    for flag in ["--token-file", "--ca"] {
        let path = exec.value(flag);
        let id = path
            .strip_prefix("${CREDENTIALS_DIRECTORY}/")
            .unwrap_or_else(|| panic!("{UNIT}: {flag} {path} is not a loaded credential"));
        let src = creds
            .get(id)
            .unwrap_or_else(|| panic!("{UNIT}: {flag} {path}: no LoadCredential={id}:…"));
        assert!(
            src.starts_with("/etc/psqd/"),
            "{UNIT}: credential {id} comes from /etc/psqd/"
        );
        assert!(
            readme.contains(src.as_str()),
            "{README} tells the user to put {src} in place"
        );
    }
    // Every variable ExecStart uses is set: by systemd, by Environment=, or by the
    // EnvironmentFile the README tells the user to write.
    let env_file = v("EnvironmentFile");
    let env_file = env_file.trim_start_matches('-');
    assert!(
        readme.contains(env_file),
        "{README} tells the user to write {env_file}"
    );
    let environment = u["Service"]
        .get("Environment")
        .cloned()
        .unwrap_or_default()
        .join(" ");
    for (i, _) in exe.match_indices("${") {
        let name: String = exe[i + 2..].chars().take_while(|c| *c != '}').collect();
        if name == "CREDENTIALS_DIRECTORY" {
            continue;
        }
        assert!(
            environment.contains(&format!("{name}=")) || readme.contains(&format!("{name}=")),
            "{UNIT}: ExecStart uses ${{{name}}}, which neither Environment= nor the \
             EnvironmentFile of {README} sets"
        );
    }
}
