//! Start-up faults: a full /dev/shm and another user's iceoryx2 services give a clear error
//! at start-up, not a crash or a hang. Both need root (a private mount namespace, and
//! becoming other users) and are skipped, saying so, without it.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gecko_testkit::{exits_within, require_root, scratch};

#[test]
fn a_full_dev_shm_is_a_clear_error_at_start_up() {
    if !require_root(
        "a_full_dev_shm_is_a_clear_error_at_start_up",
        "it mounts a 16 KiB tmpfs over /dev/shm in a private mount namespace",
    ) {
        return;
    }
    let exe = gecko_testkit::gecko_exe();
    let config = gecko_testkit::config_path("paper.toml");
    let p = format!("gecko-test-{}-shm", std::process::id());
    let out = scratch("shm");
    for role in ["controller", "plant", "run", "soak"] {
        let mut cmd = Command::new("unshare");
        cmd.args([
            "-m",
            "sh",
            "-c",
            "mount -t tmpfs -o size=16k tmpfs /dev/shm && exec \"$@\"",
            "sh",
        ])
        .arg(&exe)
        .arg(role)
        .arg("--config")
        .arg(&config);
        match role {
            "soak" => cmd.args(["--minutes", "1", "--out"]).arg(out.join("soak")),
            "run" => cmd.args(["--prefix", &p, "--out"]).arg(out.join("run")),
            _ => cmd.args(["--prefix", &p]),
        };
        let (code, err, took) = exits_within(cmd, Duration::from_secs(10));
        assert_eq!(code, Some(2), "{role}: {err}");
        assert!(
            err.contains("/dev/shm has less than"),
            "{role}: no clear error: {err}"
        );
        eprintln!(
            "full /dev/shm, gecko {role}: exit 2 after {:.0} ms: {}",
            took.as_secs_f64() * 1e3,
            err.lines().last().unwrap_or_default()
        );
    }
}

/// `cmd` run as `user` (setpriv, no supplementary groups) in `cwd`.
fn as_user(user: &str, group: &str, cwd: &Path, args: &[&str], config: &Path) -> Command {
    let mut cmd = Command::new("setpriv");
    cmd.args([
        &format!("--reuid={user}"),
        &format!("--regid={group}"),
        "--clear-groups",
    ])
    .arg(gecko_testkit::gecko_exe())
    .args(args)
    .arg("--config")
    .arg(config)
    .current_dir(cwd);
    cmd
}

fn chmod(p: &Path, mode: u32) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode))
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
}

#[test]
fn services_of_another_user_are_a_clear_error_at_start_up() {
    if !require_root(
        "services_of_another_user_are_a_clear_error_at_start_up",
        "it runs gecko as the users nobody and daemon (setpriv)",
    ) {
        return;
    }
    // A stack of its own: an iceoryx2 root and a config/iceoryx2.toml in the working directory
    // that points there (the default /tmp/iceoryx2 is shared with every other test).
    let dir = scratch("users");
    chmod(&dir, 0o755);
    let config = gecko_testkit::config_path("paper.toml");
    let p = format!("gecko-test-{}-users", std::process::id());
    for (case, shared) in [("shared", true), ("private", false)] {
        let root = dir.join(format!("iox2-{case}"));
        let cwd = dir.join(format!("cwd-{case}"));
        std::fs::create_dir_all(cwd.join("config")).unwrap_or_else(|e| panic!("{e}"));
        chmod(&cwd, 0o755);
        chmod(&cwd.join("config"), 0o755);
        std::fs::write(
            cwd.join("config/iceoryx2.toml"),
            format!(
                "[global]\nroot-path = \"{}/\"\nprefix = \"gx{}{case}_\"\n",
                root.display(),
                std::process::id()
            ),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        if shared {
            // Directories every user may write (as an administrator might prepare them):
            // the service files themselves are then what belongs to the other user.
            for d in [root.clone(), root.join("nodes"), root.join("services")] {
                std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("{e}"));
                chmod(&d, 0o1777);
            }
        } else {
            // iceoryx2 creates its directories itself, 0750 for the first user.
            chmod(&dir, 0o1777);
        }
        let mut first = as_user(
            "nobody",
            "nogroup",
            &cwd,
            &["controller", "--prefix", &p],
            &config,
        )
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{e}"));
        let services = root.join("services");
        let until = Instant::now() + Duration::from_secs(10);
        while std::fs::read_dir(&services).map_or(0, |d| d.count()) < 3 {
            assert!(
                Instant::now() < until,
                "{case}: the controller of user nobody did not create its services"
            );
            assert!(
                first.try_wait().unwrap_or(None).is_none(),
                "{case}: the controller of user nobody exited"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        for role in ["plant", "controller"] {
            let cmd = as_user("daemon", "daemon", &cwd, &[role, "--prefix", &p], &config);
            let (code, err, took) = exits_within(cmd, Duration::from_secs(10));
            assert_eq!(code, Some(2), "{case} {role}: {err}");
            let clear = if shared {
                err.contains("InsufficientPermissions") && err.contains(&p)
            } else {
                err.contains("belongs to uid 65534") && err.contains("cannot write to it")
            };
            assert!(clear, "{case} {role}: no clear error: {err}");
            eprintln!(
                "services of user nobody ({case} directories), gecko {role} as daemon: exit 2 \
                 after {:.0} ms: {}",
                took.as_secs_f64() * 1e3,
                err.lines().last().unwrap_or_default()
            );
        }
        gecko_runtime::process::terminate(&mut first, Duration::from_secs(5));
        chmod(&dir, 0o755);
    }
}
