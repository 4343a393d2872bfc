//! The systemd side of the daemon, with the real binary: READY/STATUS/WATCHDOG/STOPPING on a fake
//! NOTIFY_SOCKET, SIGHUP reloads (keeping the old config when the new one is bad), SIGTERM exits
//! promptly; and the unit passes `systemd-analyze verify`.

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;

fn config(root: &Path, extra: &str) -> String {
    format!(
        "stop_timeout_secs = 5\n{extra}\n[spool]\nroot = {root:?}\nsettle_secs = 0.2\npoll_interval_secs = 0.5\n[status]\nfile = {:?}\nsocket = {:?}\n",
        root.join("status.json"),
        root.join("status.sock")
    )
}

/// Collect notify messages until one contains `want` (or time runs out).
fn wait_msg(sock: &UnixDatagram, want: &str, secs: u64, seen: &mut Vec<String>) -> bool {
    let t0 = Instant::now();
    let mut buf = [0u8; 4096];
    while t0.elapsed() < Duration::from_secs(secs) {
        if let Ok(n) = sock.recv(&mut buf) {
            let m = String::from_utf8_lossy(&buf[..n]).into_owned();
            seen.push(m.clone());
            if m.lines().any(|l| l.starts_with(want)) {
                return true;
            }
        }
    }
    false
}

#[test]
fn daemon_speaks_sd_notify_reloads_and_stops_on_sigterm() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path().join("spool");
    let cfg = t.path().join("lampshade.toml");
    std::fs::write(&cfg, config(&root, "")).unwrap();
    let sock_path = t.path().join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
    let mut child = common::lampshade()
        .args(["daemon", "--config"])
        .arg(&cfg)
        .env("NOTIFY_SOCKET", &sock_path)
        .env("WATCHDOG_USEC", "900000")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut seen = Vec::new();
    assert!(wait_msg(&sock, "READY=1", 10, &mut seen), "no READY=1: {seen:?}");
    assert!(seen.iter().any(|m| m.contains("STATUS=queue 0")), "READY comes with a STATUS: {seen:?}");
    assert!(wait_msg(&sock, "WATCHDOG=1", 3, &mut seen), "no WATCHDOG=1: {seen:?}");

    // `lampshade status` reads the live socket.
    let out = common::lampshade().args(["status", "--json", "--config"]).arg(&cfg).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let st: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(st["pid"].as_u64(), Some(child.id() as u64));
    assert_eq!(st["accepting"], true);

    // A broken config on SIGHUP is refused with its line and column; the daemon keeps running.
    std::fs::write(&cfg, config(&root, "bogus_key = 1")).unwrap();
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGHUP)
        .unwrap();
    let t0 = Instant::now();
    loop {
        let out = common::lampshade()
            .args(["status", "--json", "--socket"])
            .arg(root.join("status.sock"))
            .output()
            .unwrap();
        let st: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        if let Some(e) = st["config_error"].as_str() {
            assert!(e.contains("lampshade.toml:2:1") && e.contains("bogus_key"), "{e}");
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(5), "reload error never reported");
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(child.try_wait().unwrap().is_none(), "daemon died on a bad reload");

    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGTERM)
        .unwrap();
    assert!(wait_msg(&sock, "STOPPING=1", 5, &mut seen), "no STOPPING=1: {seen:?}");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(6), "daemon did not exit within its stop timeout");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success());
}

#[test]
fn bad_config_is_refused_at_start_with_line_and_column() {
    let t = tempfile::tempdir().unwrap();
    let cfg = t.path().join("l.toml");
    std::fs::write(&cfg, "[spool]\nroot = \"/tmp/x\"\nsettle_secs = \"soon\"\n").unwrap();
    let out = common::lampshade().args(["daemon", "--config"]).arg(&cfg).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("l.toml:3:15"), "{err}");
}

#[test]
fn unit_file_is_hardened_and_verifies() {
    let unit =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/systemd/lampshade.service")).unwrap();
    for d in [
        "Type=notify",
        "WatchdogSec=",
        "Restart=on-failure",
        "User=lampshade",
        "SupplementaryGroups=dialout",
        "ProtectSystem=strict",
        "ReadWritePaths=/var/spool/lampshade",
        "NoNewPrivileges=true",
        "PrivateTmp=true",
        "DevicePolicy=closed",
        "DeviceAllow=char-ttyACM rw",
        "DeviceAllow=char-ttyUSB rw",
        // The drivers' devices: board UARTs for ChiTu boards, framebuffers for direct drive.
        "DeviceAllow=char-ttyAMA rw",
        "DeviceAllow=char-ttyS rw",
        "DeviceAllow=char-fb rw",
        "SupplementaryGroups=dialout video",
        "ReadWritePaths=-/srv/lampshade/usb",
        "TimeoutStopSec=",
    ] {
        assert!(unit.lines().any(|l| l.starts_with(d)), "unit lacks {d}");
    }
    // systemd's default soft limit of 1 024 descriptors is not the daemon's (issue 33): the unit
    // sets a hard limit the daemon raises its soft one to.
    let nofile: Vec<u64> =
        unit.lines().filter_map(|l| l.strip_prefix("LimitNOFILE=")).filter_map(|v| v.parse().ok()).collect();
    assert!(nofile.len() == 1 && nofile[0] >= 8192, "LimitNOFILE: {nofile:?}");
    // No network for serial printers; the drop-in for SDCP network printers opens IPv4 and IPv6 only.
    assert!(
        unit.lines().any(|l| l == "RestrictAddressFamilies=AF_UNIX"),
        "the unit keeps the network closed"
    );
    let dropin = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/systemd/lampshade.service.d/sdcp-network.conf"
    ))
    .unwrap();
    let families: Vec<&str> = dropin.lines().filter(|l| l.starts_with("RestrictAddressFamilies=")).collect();
    assert_eq!(families, ["RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6"], "{dropin}");
    assert!(dropin.lines().any(|l| l == "[Service]"));
    // [http] opens the network the same way, by its own drop-in, and only that.
    let http = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/systemd/lampshade.service.d/http.conf"
    ))
    .unwrap();
    let live: Vec<&str> = http.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()).collect();
    assert_eq!(live, ["[Service]", "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6"], "{http}");
    // A farm host opens TCP for the database the same way and takes the URL as a credential.
    let farm = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/systemd/lampshade.service.d/farm.conf"
    ))
    .unwrap();
    let families: Vec<&str> = farm.lines().filter(|l| l.starts_with("RestrictAddressFamilies=")).collect();
    assert_eq!(families, ["RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6"], "{farm}");
    assert!(farm.lines().any(|l| l == "LoadCredential=queue-url:/etc/lampshade/queue-url"), "{farm}");
    assert!(farm.lines().any(|l| l == "[Service]") && farm.lines().any(|l| l == "[Unit]"), "{farm}");
    let rules =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/systemd/99-lampshade.rules")).unwrap();
    assert!(
        rules.lines().filter(|l| l.starts_with("SUBSYSTEM==\"tty\"") && l.contains("SYMLINK+=")).count() >= 1
    );
    if Command::new("systemd-analyze").arg("--version").output().is_err() {
        println!("note: systemd-analyze not installed; skipping `systemd-analyze verify`");
        return;
    }
    // Verify checks that ExecStart exists: point it at the binary under test.
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join("lampshade.service");
    std::fs::write(&p, unit.replace("/usr/local/bin/lampshade", common::BIN)).unwrap();
    let out = Command::new("systemd-analyze").arg("verify").arg(&p).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success() && text.trim().is_empty(), "systemd-analyze verify: {text}");
    // The unit as the drop-in makes it for a host with network printers verifies too.
    let net = t.path().join("lampshade-net.service");
    let merged = std::fs::read_to_string(&p)
        .unwrap()
        .replace("RestrictAddressFamilies=AF_UNIX\n", &format!("{}\n", families[0]));
    std::fs::write(&net, merged).unwrap();
    let out = Command::new("systemd-analyze").arg("verify").arg(&net).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(
        out.status.success() && text.trim().is_empty(),
        "systemd-analyze verify (network drop-in): {text}"
    );
}
