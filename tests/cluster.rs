//! The shipped cluster files under configs/cluster/, as far as a machine without a cluster
//! can take them: the Containerfile copies paths that exist and builds gecko; the
//! Kubernetes manifest parses (PyYAML) and its Indexed Job, N and merge agree, and its
//! containers' commands, run here as processes (one per completion index, at once), give
//! the unsharded run's outputs; the Slurm scripts pass `bash -n`, their array is 0-(N-1), and
//! run as the array's tasks and the merge they give the same; submit.sh queues the merge
//! with --dependency=afterok on the array (against a stand-in sbatch).
//!
//! The manifest's test needs python3 with PyYAML (tests/install-peers installs it); without it that
//! test prints why and passes, except under tests/run or CI, where it fails.

#[path = "campaign/common.rs"]
mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use common::{assert_same_outputs, short_ranges, unsharded};
use serde_json::Value;

fn cluster(name: &str) -> PathBuf {
    gecko_testkit::repo().join("configs/cluster").join(name)
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap_or_else(|| panic!("{}", p.display()))
}

/// PATH with the gecko under test first, as the image has it on PATH.
fn path_with_gecko() -> String {
    let exe = gecko_testkit::gecko_exe();
    let dir = exe.parent().unwrap_or_else(|| panic!("{}", exe.display()));
    format!(
        "{}:{}",
        dir.display(),
        std::env::var("PATH").unwrap_or_default()
    )
}

/// Starts every command at once and waits for all; each must exit 0.
fn all_at_once(cmds: Vec<Command>, what: &str) {
    let children: Vec<_> = cmds
        .into_iter()
        .map(|mut c| {
            c.stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap_or_else(|e| panic!("{what}: {e}"))
        })
        .collect();
    for (k, c) in children.into_iter().enumerate() {
        let o = c.wait_with_output().unwrap_or_else(|e| panic!("{e}"));
        exited(&o, Some(0), &format!("{what} {k}"));
    }
}

fn exited(o: &Output, code: Option<i32>, what: &str) {
    assert_eq!(
        o.status.code(),
        code,
        "{what}\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn output(mut c: Command) -> Output {
    c.output().unwrap_or_else(|e| panic!("{c:?}: {e}"))
}

#[test]
fn the_containerfile_builds_gecko_from_paths_that_exist() {
    let text = read(&cluster("Containerfile"));
    let repo = gecko_testkit::repo();
    let lines: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect();
    let mut copies = 0;
    let mut workdirs = Vec::new();
    for l in &lines {
        let words: Vec<&str> = l.split_whitespace().collect();
        match words.first() {
            Some(&"COPY") if !words[1].starts_with("--from") => {
                for src in &words[1..words.len() - 1] {
                    assert!(repo.join(src).exists(), "COPY {src}: not in the repo");
                    copies += 1;
                }
            }
            Some(&"WORKDIR") => workdirs.push(words[1]),
            _ => {}
        }
    }
    assert!(copies >= 6, "{copies} COPY sources");
    // Every workspace member is copied (cargo reads them all).
    let manifest = read(&repo.join("Cargo.toml"));
    for top in [
        "services",
        "bridge",
        "tests",
        "assets",
        "configs",
        "Cargo.lock",
    ] {
        assert!(
            lines
                .iter()
                .any(|l| l.starts_with(&format!("COPY {top}"))
                    || l.split_whitespace().any(|w| w == top)),
            "{top} not copied"
        );
    }
    // The build, and its binary where the runtime stage takes it from.
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("RUN cargo build --release --locked -p gecko-cli")),
        "no cargo build of gecko-cli"
    );
    let cli = read(&repo.join("services/cli/Cargo.toml"));
    assert!(cli.contains("name = \"gecko-cli\"") && cli.contains("name = \"gecko\""));
    assert_eq!(workdirs.first(), Some(&"/src"));
    assert!(lines.contains(&"COPY --from=build /src/target/release/gecko /usr/local/bin/gecko"));
    assert_eq!(workdirs.last(), Some(&"/opt/gecko"));
    // The toolchain is at least the workspace's rust-version.
    let from = lines
        .iter()
        .find(|l| l.starts_with("FROM docker.io/library/rust:"))
        .unwrap_or_else(|| panic!("no rust build stage"));
    let tag = from["FROM docker.io/library/rust:".len()..]
        .split('-')
        .next()
        .unwrap_or("");
    let need = manifest
        .lines()
        .find_map(|l| l.strip_prefix("rust-version = \""))
        .and_then(|v| v.strip_suffix('"'))
        .unwrap_or_else(|| panic!("no rust-version in Cargo.toml"));
    let version = |v: &str| -> Vec<u32> { v.split('.').map(|p| p.parse().unwrap_or(0)).collect() };
    assert!(
        version(tag) >= version(need),
        "rust:{tag} < rust-version {need}"
    );
    // It runs gecko sweep on a config the image holds.
    assert!(lines.contains(&"ENTRYPOINT [\"gecko\"]"));
    let cmd = lines
        .iter()
        .find_map(|l| l.strip_prefix("CMD "))
        .unwrap_or_else(|| panic!("no CMD"));
    let cmd: Vec<String> = serde_json::from_str(cmd).unwrap_or_else(|e| panic!("CMD: {e}"));
    assert_eq!(cmd[0], "sweep");
    let at = cmd
        .iter()
        .position(|a| a == "--config")
        .unwrap_or(usize::MAX);
    let config = cmd
        .get(at + 1)
        .unwrap_or_else(|| panic!("CMD has no --config"));
    assert!(repo.join(config).exists(), "{config}");
}

/// The manifest's documents as JSON, through PyYAML (None, with the reason printed, if
/// python3 or PyYAML is missing and the peers are not required).
fn manifest() -> Option<Vec<Value>> {
    let path = cluster("sweep-job.yaml");
    let probe = Command::new("python3")
        .args([
            "-c",
            "import json, sys, yaml; \
             print(json.dumps(list(yaml.safe_load_all(open(sys.argv[1])))))",
            s(&path),
        ])
        .output();
    let reason = match probe {
        Err(e) => format!("python3 cannot be run: {e}"),
        Ok(o) if o.status.success() => {
            let docs: Vec<Value> = serde_json::from_slice(&o.stdout)
                .unwrap_or_else(|e| panic!("the manifest as JSON: {e}"));
            return Some(docs);
        }
        Ok(o) => {
            let err = String::from_utf8_lossy(&o.stderr).to_string();
            assert!(
                err.contains("No module named 'yaml'"),
                "sweep-job.yaml does not parse: {err}"
            );
            "PyYAML is not installed".to_string()
        }
    };
    assert!(
        !gecko_testkit::peers_required(),
        "the test peers are required and {reason}; tests/install-peers installs it"
    );
    eprintln!("SKIPPED the manifest's test: {reason} (tests/install-peers installs it)");
    None
}

fn str_of<'a>(v: &'a Value, what: &str) -> &'a str {
    v.as_str()
        .unwrap_or_else(|| panic!("{what}: not a string: {v}"))
}

/// A container's `sh -c` script.
fn script(c: &Value) -> String {
    let cmd = c["command"]
        .as_array()
        .unwrap_or_else(|| panic!("no command: {c}"));
    assert_eq!(cmd.len(), 3, "{c}");
    assert_eq!((&cmd[0], &cmd[1]), (&Value::from("sh"), &Value::from("-c")));
    str_of(&cmd[2], "the script").to_string()
}

/// A container's env as a map.
fn env(c: &Value) -> BTreeMap<String, String> {
    c["env"]
        .as_array()
        .unwrap_or_else(|| panic!("no env: {c}"))
        .iter()
        .map(|e| {
            (
                str_of(&e["name"], "env name").to_string(),
                str_of(&e["value"], "env value").to_string(),
            )
        })
        .collect()
}

/// The claim a pod spec mounts as `data`, and where the container mounts it.
fn data_volume(pod: &Value, c: &Value) -> (String, String) {
    let vols = pod["volumes"]
        .as_array()
        .unwrap_or_else(|| panic!("no volumes"));
    assert_eq!(vols.len(), 1);
    let name = str_of(&vols[0]["name"], "volume name");
    let claim = str_of(&vols[0]["persistentVolumeClaim"]["claimName"], "claimName");
    let mounts = c["volumeMounts"]
        .as_array()
        .unwrap_or_else(|| panic!("no mounts"));
    assert_eq!(mounts.len(), 1);
    assert_eq!(mounts[0]["name"], name);
    (
        claim.to_string(),
        str_of(&mounts[0]["mountPath"], "mountPath").to_string(),
    )
}

/// `sh -c SCRIPT` with the container's env, `overrides` on top, gecko on PATH, from the
/// repo's root (the image's /opt/gecko holds configs/ as the repo does).
fn container_cmd(
    script: &str,
    env: &BTreeMap<String, String>,
    overrides: &[(&str, &str)],
) -> Command {
    let mut c = Command::new("sh");
    c.args(["-c", script])
        .current_dir(gecko_testkit::repo())
        .envs(env)
        .env("PATH", path_with_gecko())
        .env("RUST_LOG", "warn");
    for (k, v) in overrides {
        c.env(k, v);
    }
    c
}

#[test]
fn the_kubernetes_manifest_runs_n_indexed_shards_and_merges_them() {
    let Some(docs) = manifest() else { return };
    let kinds: Vec<&str> = docs.iter().map(|d| str_of(&d["kind"], "kind")).collect();
    assert_eq!(kinds, ["PersistentVolumeClaim", "Job", "Job"]);
    let pvc = &docs[0];
    assert_eq!(pvc["spec"]["accessModes"][0], "ReadWriteMany");
    let claim = str_of(&pvc["metadata"]["name"], "the claim's name");
    let (shards, merge) = (&docs[1], &docs[2]);
    assert_eq!(shards["apiVersion"], "batch/v1");

    // The shards: an Indexed Job of N completions, pod K running --shard K/N.
    let spec = &shards["spec"];
    assert_eq!(spec["completionMode"], "Indexed");
    let n = spec["completions"]
        .as_u64()
        .unwrap_or_else(|| panic!("completions"));
    let parallelism = spec["parallelism"]
        .as_u64()
        .unwrap_or_else(|| panic!("parallelism"));
    assert!(
        n >= 2 && (1..=n).contains(&parallelism),
        "{n} {parallelism}"
    );
    let pod = &spec["template"]["spec"];
    assert_eq!(
        pod["restartPolicy"], "Never",
        "podFailurePolicy needs Never"
    );
    let shard = &pod["containers"][0];
    assert!(pod["containers"].as_array().is_some_and(|c| c.len() == 1));
    let shard_script = script(shard);
    assert!(
        shard_script.contains(&format!("--shard \"$JOB_COMPLETION_INDEX/{n}\""))
            && shard_script.contains("--out \"$CAMPAIGN_DIR/shard-$JOB_COMPLETION_INDEX\""),
        "{shard_script}"
    );
    // Bad input (exit 2) fails the Job at once; exit 1 (a barrier broke) is mapped to 0.
    let rule = &spec["podFailurePolicy"]["rules"][0];
    assert_eq!(rule["action"], "FailJob");
    assert_eq!(rule["onExitCodes"]["containerName"], shard["name"]);
    assert_eq!(rule["onExitCodes"]["values"], serde_json::json!([2]));
    let shard_env = env(shard);
    let (shard_claim, shard_mount) = data_volume(pod, shard);
    assert_eq!(shard_claim, claim);
    let dir = &shard_env["CAMPAIGN_DIR"];
    assert!(
        dir.starts_with(&format!("{shard_mount}/")),
        "{dir} outside {shard_mount}"
    );
    let containerfile = read(&cluster("Containerfile"));
    let workdir = containerfile
        .lines()
        .filter_map(|l| l.strip_prefix("WORKDIR "))
        .next_back()
        .unwrap_or_else(|| panic!("no WORKDIR"));
    assert_eq!(shard["workingDir"], workdir);

    // The merge: waits for the N shard.json, then merges shard-0 .. shard-(N-1).
    assert_eq!(merge["spec"]["completionMode"], Value::Null);
    let mpod = &merge["spec"]["template"]["spec"];
    let wait = &mpod["initContainers"][0];
    let wait_script = script(wait);
    assert!(
        wait_script.contains(&format!("-lt {n} ]"))
            && wait_script.contains("$CAMPAIGN_DIR/shard-$k/shard.json"),
        "{wait_script}"
    );
    let merger = &mpod["containers"][0];
    let merge_script = script(merger);
    let listed: Vec<u64> = merge_script
        .split("\"$CAMPAIGN_DIR/shard-")
        .skip(1)
        .map(|rest| {
            rest.split('"')
                .next()
                .and_then(|k| k.parse().ok())
                .unwrap_or_else(|| panic!("{rest}"))
        })
        .collect();
    assert_eq!(listed, (0..n).collect::<Vec<_>>(), "{merge_script}");
    assert!(merge_script.contains("gecko sweep merge --out \"$CAMPAIGN_DIR/merged\""));
    for c in [wait, merger] {
        assert_eq!(c["image"], shard["image"]);
        assert_eq!(env(c)["CAMPAIGN_DIR"], *dir);
        assert_eq!(
            data_volume(mpod, c),
            (claim.to_string(), shard_mount.clone())
        );
    }
    assert_eq!(merger["workingDir"], workdir);

    // Run them: N shard containers at once, the wait, the merge; against the unsharded run.
    let root = gecko_testkit::scratch("cluster-k8s");
    let ranges = short_ranges(&root);
    let campaign = root.join("campaign");
    let scenarios = (n + 2).to_string();
    let over = [
        ("CAMPAIGN_DIR", s(&campaign)),
        ("RANGES", s(&ranges)),
        ("SCENARIOS", scenarios.as_str()),
    ];
    let reference = root.join("unsharded");
    unsharded(
        &gecko_testkit::repo(),
        &[
            "--config",
            &shard_env["CONFIG"],
            "--ranges",
            s(&ranges),
            "--n",
            &scenarios,
            "--seed",
            &shard_env["SEED"],
        ],
        &campaign.join("merged"),
        &reference,
    );
    let pods: Vec<Command> = (0..n)
        .map(|k| {
            let mut c = container_cmd(&shard_script, &shard_env, &over);
            c.env("JOB_COMPLETION_INDEX", k.to_string());
            c
        })
        .collect();
    all_at_once(pods, "shard pod");
    let (code, err, _) = gecko_testkit::exits_within(
        container_cmd(&wait_script, &env(wait), &over),
        Duration::from_secs(20),
    );
    assert_eq!(code, Some(0), "{err}");
    let o = output(container_cmd(&merge_script, &env(merger), &over));
    exited(&o, Some(0), "the merge container");
    assert_same_outputs(&reference, &campaign.join("merged"));
    // A pod given an index outside 0..N-1 exits 2, which the failure policy turns into a
    // failed Job.
    let mut bad = container_cmd(&shard_script, &shard_env, &over);
    bad.env("JOB_COMPLETION_INDEX", n.to_string());
    exited(&output(bad), Some(2), "index N");
}

/// The N of `#SBATCH --array=0-(N-1)`.
fn array_size(script: &str) -> u64 {
    let range = script
        .lines()
        .find_map(|l| l.strip_prefix("#SBATCH --array="))
        .unwrap_or_else(|| panic!("no #SBATCH --array"));
    let last = range
        .strip_prefix("0-")
        .and_then(|r| r.parse::<u64>().ok())
        .unwrap_or_else(|| panic!("--array={range} is not 0-(N-1)"));
    last + 1
}

fn slurm(name: &str) -> PathBuf {
    cluster("slurm").join(name)
}

fn bash(script: &Path) -> Command {
    let mut c = Command::new("bash");
    c.arg(script)
        .current_dir(gecko_testkit::repo())
        .env("RUST_LOG", "warn")
        .env("GECKO", gecko_testkit::gecko_exe());
    c
}

#[test]
fn the_slurm_array_and_its_dependent_merge_give_the_unsharded_run() {
    for f in ["sweep-shards.sbatch", "sweep-merge.sbatch", "submit.sh"] {
        let o = output({
            let mut c = Command::new("bash");
            c.arg("-n").arg(slurm(f));
            c
        });
        exited(&o, Some(0), &format!("bash -n {f}"));
    }
    let shards_script = slurm("sweep-shards.sbatch");
    let n = array_size(&read(&shards_script));
    assert!(n >= 2, "{n}");

    let root = gecko_testkit::scratch("cluster-slurm");
    let ranges = short_ranges(&root);
    let campaign = root.join("campaign");
    let scenarios = (n + 2).to_string();
    let reference = root.join("unsharded");
    // The scripts' defaults: configs/paper.toml, seed 1.
    unsharded(
        &gecko_testkit::repo(),
        &[
            "--config",
            "configs/paper.toml",
            "--ranges",
            s(&ranges),
            "--n",
            &scenarios,
            "--seed",
            "1",
        ],
        &campaign.join("merged"),
        &reference,
    );
    // The array's tasks as Slurm starts them.
    let task = |k: u64, min: u64, max: u64, count: u64| {
        let mut c = bash(&shards_script);
        c.env("CAMPAIGN_DIR", &campaign)
            .env("RANGES", &ranges)
            .env("SCENARIOS", &scenarios)
            .env("SLURM_ARRAY_TASK_ID", k.to_string())
            .env("SLURM_ARRAY_TASK_MIN", min.to_string())
            .env("SLURM_ARRAY_TASK_MAX", max.to_string())
            .env("SLURM_ARRAY_TASK_COUNT", count.to_string())
            .env("SLURM_CPUS_PER_TASK", "1");
        c
    };
    all_at_once((0..n).map(|k| task(k, 0, n - 1, n)).collect(), "array task");
    let merge = |shards: Option<u64>| {
        let mut c = bash(&slurm("sweep-merge.sbatch"));
        c.env("CAMPAIGN_DIR", &campaign);
        if let Some(k) = shards {
            c.env("SHARDS", k.to_string());
        } else {
            c.env_remove("SHARDS");
        }
        output(c)
    };
    exited(&merge(Some(n)), Some(0), "the merge job");
    assert_same_outputs(&reference, &campaign.join("merged"));
    // Without SHARDS the merge says so; with too few it names the shards left out.
    let o = merge(None);
    assert_ne!(o.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&o.stderr).contains("SHARDS (the number of shards, N)"));
    let o = merge(Some(n - 1));
    exited(&o, Some(2), "a merge of N-1 shards");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!("missing shard(s) {}/{n}", n - 1)),
        "{err}"
    );
    // An array with a step (0-8:2) is refused before anything runs.
    let o = output(task(2, 0, 8, 5));
    exited(&o, Some(2), "a stepped array");
    assert!(String::from_utf8_lossy(&o.stderr).contains("--array=0-(N-1)"));

    // submit.sh: the array, then the merge after it with afterok and SHARDS=N, against an
    // sbatch that logs its arguments and answers as `sbatch --parsable` does.
    let bin = root.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let fake = bin.join("sbatch");
    std::fs::write(
        &fake,
        "#!/bin/sh\necho \"$*\" >> \"$SBATCH_LOG\"\nn=$(wc -l < \"$SBATCH_LOG\")\n\
         echo \"$((4241 + n));testcluster\"\n",
    )
    .unwrap();
    let chmod = output({
        let mut c = Command::new("chmod");
        c.arg("+x").arg(&fake);
        c
    });
    exited(&chmod, Some(0), "chmod");
    let log = root.join("sbatch.log");
    let o = output({
        let mut c = bash(&slurm("submit.sh"));
        c.env("SBATCH_LOG", &log).env(
            "PATH",
            format!(
                "{}:{}",
                bin.display(),
                std::env::var("PATH").unwrap_or_default()
            ),
        );
        c
    });
    exited(&o, Some(0), "submit.sh");
    let calls = read(&log);
    let calls: Vec<&str> = calls.lines().collect();
    assert_eq!(calls.len(), 2, "{calls:?}");
    assert!(
        calls[0].starts_with("--parsable ") && calls[0].ends_with("/sweep-shards.sbatch"),
        "{}",
        calls[0]
    );
    assert!(
        calls[1].contains("--dependency=afterok:4242 ")
            && calls[1].contains(&format!("--export=ALL,SHARDS={n} "))
            && calls[1].ends_with("/sweep-merge.sbatch"),
        "{}",
        calls[1]
    );
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(
        said.contains(&format!(
            "shards: job 4242 (array 0-{}), merge: job 4243",
            n - 1
        )),
        "{said}"
    );
}
