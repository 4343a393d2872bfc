//! `sdcp` V1 end to end on loopback: the real binary's `print --driver sdcp` and `discover`
//! against `mock-printer --dialect sdcp-v1` (a mock SDCP V1 printer: UDP discovery and `M66666`,
//! an MQTT client of the host's broker, downloads by Cmd 256 with MD5, its own print clock), with
//! the embedded broker and with the machine's Mosquitto; the real daemon printing a queued job; and
//! the driver in-process where the test must answer a printer error or let go and prove a print.

use lampshade::printer::driver::{control_channel, CancellationToken, Control, DriverEvent, DriverKind};
use lampshade::printer::driver::{DriverSpec, JobFile, Outcome, Start};
use lampshade::printer::journal::read_journal;
use lampshade::printer::sdcp::broker::BrokerConfig;
use lampshade::printer::sdcp::file_server::FileServer;
use lampshade::printer::sdcp::mock::{SdcpFaults, SdcpMock, SdcpMockOptions};
use lampshade::printer::sdcp::Protocol;
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::sdcp::{free_tcp_port, free_udp_port, noisy_job, unique_mainboard, LAYERS, PROFILE, RES, SCALE};
use common::{expected_journal, Mock, BIN};

/// The machine's Mosquitto.
const MOSQUITTO: &str = "127.0.0.1:1883";

struct Rig {
    dir: tempfile::TempDir,
    /// The mock's UDP address.
    addr: String,
    mainboard: String,
    storage: PathBuf,
    journal: PathBuf,
    downloads: PathBuf,
    job: PathBuf,
    cfg: PathBuf,
    printer: &'static str,
    mock: Option<Mock>,
}

/// True once something answers `M99999` at `addr`.
fn answers(addr: &str) -> bool {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    s.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let _ = s.send_to(b"M99999", addr);
    let mut buf = [0u8; 4096];
    s.recv_from(&mut buf).is_ok()
}

impl Rig {
    fn new(mock_args: &[&str]) -> Rig {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("profiles.toml");
        std::fs::write(&cfg, PROFILE).unwrap();
        let mut r = Rig {
            addr: format!("127.0.0.1:{}", free_udp_port()),
            mainboard: unique_mainboard(),
            storage: dir.path().join("printer-storage"),
            journal: dir.path().join("journal.jsonl"),
            downloads: dir.path().join("downloads.log"),
            job: noisy_job(&dir.path().join("ring.goo")),
            cfg,
            dir,
            printer: "tiny-sdcp",
            mock: None,
        };
        r.start(mock_args);
        r
    }

    fn start(&mut self, extra: &[&str]) {
        let child = Command::new(BIN)
            .args(["mock-printer", "--dialect", "sdcp-v1", "--listen", &self.addr, "--printer", self.printer])
            .args(["--mainboard-id", &self.mainboard])
            .arg("--config")
            .arg(&self.cfg)
            .arg("--storage")
            .arg(&self.storage)
            .args(["--time-scale", SCALE])
            .arg("--journal")
            .arg(&self.journal)
            .arg("--upload-log")
            .arg(&self.downloads)
            .args(extra)
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mock = Mock(child);
        let t0 = Instant::now();
        while !answers(&self.addr) {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "the mock SDCP V1 printer did not answer on {}",
                self.addr
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        self.mock = Some(mock);
    }

    /// `print --driver sdcp` with the embedded broker and file server on free loopback ports.
    fn print(&self, extra: &[&str]) -> Output {
        Command::new(BIN)
            .args(["print", "--driver", "sdcp", "--address", &self.addr, "--time-scale", SCALE])
            .args(["--broker-listen", "127.0.0.1:0", "--serve", "127.0.0.1:0"])
            .arg("--job")
            .arg(&self.job)
            .args(extra)
            .output()
            .unwrap()
    }

    /// One line per download the printer made: (URL path, outcome).
    fn downloads(&self) -> Vec<(String, String)> {
        std::fs::read_to_string(&self.downloads)
            .unwrap_or_default()
            .lines()
            .map(|l| {
                let mut w = l.splitn(4, ' ');
                let path = w.next().unwrap().to_string();
                let _offset = w.next();
                let _len = w.next();
                (path, w.next().unwrap_or("").to_string())
            })
            .collect()
    }
}

/// A finished print: every layer exposed once, in order, from the file as downloaded, and
/// progress reported to N of N.
fn assert_printed_whole(r: &Rig, out: &Output) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("layer {LAYERS} of {LAYERS}")), "{stderr}");
    let j = read_journal(&r.journal).unwrap();
    let name = j.first().map(|e| e.job.clone()).unwrap_or_default();
    assert!(name.starts_with("lampshade-") && name.ends_with(".goo"), "{name}");
    assert_eq!(j, expected_journal(&r.job, &name));
}

#[test]
fn a_v1_printer_found_by_its_discovery_answer_downloads_the_job_and_prints_it_whole() {
    let r = Rig::new(&[]);
    // No --protocol: the answer's ProtocolVersion says V1.
    let out = r.print(&[]);
    assert_printed_whole(&r, &out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("the printer downloaded"), "{stderr}");
    let d = r.downloads();
    assert_eq!(d.len(), 1, "one download: {d:?}");
    assert_eq!(d[0].1, "ok");
    // An unguessable path: a 128-bit token, then the file's name.
    let token = d[0].0.trim_start_matches('/').split('/').next().unwrap();
    assert!(token.len() == 32 && token.chars().all(|c| c.is_ascii_hexdigit()), "{d:?}");
}

#[test]
fn a_dropped_broker_link_is_rejoined_and_the_print_followed_to_the_end() {
    let r = Rig::new(&["--faults", "disconnect-at=6"]);
    let out = r.print(&["--protocol", "v1"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("link lost") && stderr.contains("reconnected"), "{stderr}");
    assert_printed_whole(&r, &out);
    let reported: Vec<u32> = stderr
        .lines()
        .filter_map(|l| l.strip_prefix("layer ")?.split_whitespace().next()?.parse().ok())
        .collect();
    assert_eq!(reported, (1..=LAYERS).collect::<Vec<_>>(), "{stderr}");
}

#[test]
fn a_v1_printer_that_rebooted_mid_print_ends_interrupted() {
    let r = Rig::new(&["--faults", "reboot-at=5"]);
    let out = r.print(&["--protocol", "v1"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("interrupted after layer") && stderr.contains("rebooted"), "{stderr}");
    assert_eq!(
        read_journal(&r.journal).unwrap().len(),
        6,
        "the printer exposed layers 0..=5 before it rebooted"
    );
}

#[test]
fn a_job_for_another_display_fails_before_the_printer_downloads_anything() {
    let mut r = Rig::new(&[]);
    r.mock = None;
    r.printer = "saturn3-ultra";
    r.start(&[]);
    let out = r.print(&["--protocol", "v1"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("sliced for 256x128 px") && stderr.contains("Resolution \"11520x5120\""),
        "{stderr}"
    );
    assert!(r.downloads().is_empty(), "nothing downloaded: {:?}", r.downloads());
    assert!(read_journal(&r.journal).map_or(true, |j| j.is_empty()));
}

#[test]
fn a_corrupted_download_fails_the_printers_md5_check_and_is_offered_again() {
    let r = Rig::new(&["--faults", "download-corrupt=0"]);
    let out = r.print(&["--protocol", "v1"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("check of the download failed") && stderr.contains("again"), "{stderr}");
    let d = r.downloads();
    assert_eq!(d.iter().map(|x| x.1.as_str()).collect::<Vec<_>>(), ["corrupted md5-failed", "ok"], "{d:?}");
    assert_ne!(d[0].0, d[1].0, "each offer has its own path");
    assert_printed_whole(&r, &out);
}

#[test]
fn a_v1_printer_prints_through_the_machines_mosquitto() {
    if std::net::TcpStream::connect_timeout(&MOSQUITTO.parse().unwrap(), Duration::from_millis(300)).is_err()
    {
        println!("skipped: no MQTT broker listens on {MOSQUITTO}");
        return;
    }
    let r = Rig::new(&["--faults", "disconnect-at=4"]);
    let out = r.print(&["--protocol", "v1", "--broker", &format!("mqtt://{MOSQUITTO}")]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("reconnected"), "{stderr}");
    assert_printed_whole(&r, &out);
}

#[test]
fn discovery_lists_v1_and_v3_printers_with_their_version() {
    // Two loopback addresses, one discovery port: a V1 printer on one, a V3 on the other.
    let udp = free_udp_port();
    let v1_addr = format!("127.0.0.2:{udp}");
    if std::net::UdpSocket::bind(&v1_addr).is_err() {
        println!("skipped: cannot bind {v1_addr}");
        return;
    }
    let mut r = Rig::new(&[]);
    r.mock = None;
    r.addr = v1_addr;
    r.start(&[]);
    let dir = tempfile::tempdir().unwrap();
    let v3_tcp = free_tcp_port();
    let mut o = SdcpMockOptions::new(format!("127.0.0.1:{v3_tcp}").parse().unwrap(), dir.path().join("s"));
    o.discovery = Some(format!("127.0.0.1:{udp}").parse().unwrap());
    o.resolution = RES;
    let v3_id = unique_mainboard();
    o.mainboard_id = v3_id.clone();
    let _v3 = SdcpMock::spawn(o).unwrap();
    let out = Command::new(BIN)
        .args(["discover", "--timeout", "0.5", "--to", "127.0.0.1", "--to", "127.0.0.2"])
        .args(["--port", &udp.to_string(), "--control-port", &v3_tcp.to_string()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line = |id: &str| {
        stdout.lines().find(|l| l.contains(id)).unwrap_or_else(|| panic!("{id} in {stdout}")).to_string()
    };
    let l1 = line(&r.mainboard);
    assert!(l1.contains("V1.0.0") && l1.contains("256x128") && l1.contains("127.0.0.2"), "{l1}");
    let l3 = line(&v3_id);
    assert!(l3.contains("V3.0.0") && l3.contains("256x128") && l3.contains("127.0.0.1"), "{l3}");
}

/// The daemon prints a queued job on a V1 printer of its config (`protocol = "v1"`, `[sdcp]`).
#[test]
fn the_daemon_prints_a_queued_job_on_an_sdcp_v1_printer() {
    use lampshade::farm::spool::{read_records, JobState};
    let r = Rig::new(&[]);
    let root = r.dir.path().join("spool");
    let id = "ring-20261224-1";
    common::farm::queue_sliced_job(&root, id, &r.job, "tiny-sdcp", LAYERS);
    let cfg = format!(
        "on_printer_failure = \"fail\"\n[spool]\nroot = {root:?}\nsettle_secs = 0.2\npoll_interval_secs = 0.5\n\
         [sdcp]\nbroker_listen = \"127.0.0.1:{}\"\nserve = \"127.0.0.1:0\"\n\
         {PROFILE}[[printer]]\nname = \"s3u-1\"\ndriver = \"sdcp\"\nprotocol = \"v1\"\naddress = \"{}\"\n\
         time_scale = 0.02\nprofile = \"tiny-sdcp\"\nmaterial = \"standard\"\n",
        free_tcp_port(),
        r.addr
    );
    let cfg_path = r.dir.path().join("lampshade.toml");
    std::fs::write(&cfg_path, cfg).unwrap();
    let log = r.dir.path().join("daemon.log");
    let daemon = Mock(
        Command::new(BIN)
            .args(["daemon", "--config"])
            .arg(&cfg_path)
            .env("RUST_LOG", "info")
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    let t0 = Instant::now();
    let done = loop {
        if let Some(d) = read_records(&root.join("done")).into_iter().find(|j| j.id == id) {
            break d;
        }
        let failed = read_records(&root.join("failed"));
        assert!(
            failed.is_empty() && t0.elapsed() < Duration::from_secs(60),
            "the job did not finish: failed {failed:?}\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    drop(daemon);
    assert_eq!(done.state, JobState::Done, "{done:?}");
    let name = lampshade::printer::job_name::file_name_for(
        &format!("{id}.c0"),
        lampshade::slice::format::Format::Goo,
    );
    let j = read_journal(&r.journal).unwrap();
    assert_eq!(j, expected_journal(&root.join("done").join(id).join("job.goo"), &name));
}

/// An in-process V1 mock and a spec for it (embedded broker and file server on free ports).
fn v1_rig(dir: &std::path::Path, faults: SdcpFaults) -> (SdcpMock, DriverSpec, PathBuf) {
    let job_path = noisy_job(&dir.join("ring.goo"));
    let mut o = SdcpMockOptions::new("127.0.0.1:0".parse().unwrap(), dir.join("storage"));
    o.protocol = Protocol::V1;
    o.resolution = RES;
    o.time_scale = 0.02;
    o.mainboard_id = unique_mainboard();
    o.faults = faults;
    let mock = SdcpMock::spawn(o).unwrap();
    let mut spec = DriverSpec::new("s3u", DriverKind::Sdcp, "");
    spec.address = Some(mock.addr().to_string());
    spec.time_scale = 0.02;
    spec.sdcp.protocol = Some(Protocol::V1);
    spec.sdcp.broker = BrokerConfig::Embedded("127.0.0.1:0".parse().unwrap());
    spec.sdcp.serve = "127.0.0.1:0".parse().unwrap();
    (mock, spec, job_path)
}

/// In-process: a printer error pauses the print in the printer's words; a resume finishes it.
#[test]
fn a_v1_printer_error_pauses_in_its_own_words_and_resume_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let (mock, spec, job_path) =
        v1_rig(dir.path(), SdcpFaults { error_at: Some(3), ..SdcpFaults::default() });
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (outcome, events) = rt.block_on(async move {
        let mut d = lampshade::printer::open_driver(spec).unwrap();
        let job = JobFile::open("job-7", &job_path).unwrap();
        d.connect().await.unwrap();
        d.check(&job).await.unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (ctl, ctl_rx) = control_channel();
        let collector = tokio::spawn(async move {
            let mut seen = Vec::new();
            while let Some(e) = rx.recv().await {
                if matches!(e, DriverEvent::Paused { printer_error: true, .. }) {
                    let _ = ctl.send(Control::Resume);
                }
                seen.push(e);
            }
            seen
        });
        let outcome = d.print(&job, Start::Beginning, tx, ctl_rx, CancellationToken::new()).await;
        d.close().await;
        (outcome, collector.await.unwrap())
    });
    assert_eq!(outcome.unwrap(), Outcome::Finished, "{events:?}");
    let paused: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            DriverEvent::Paused { reason, printer_error } => Some((reason.clone(), *printer_error)),
            _ => None,
        })
        .collect();
    assert_eq!(
        paused,
        vec![("resin level low detected (ErrorStatusReason 3)".to_string(), true)],
        "{events:?}"
    );
    let finished: Vec<u32> = events
        .iter()
        .filter_map(|e| if let DriverEvent::LayerFinished(p) = e { Some(p.layer) } else { None })
        .collect();
    assert_eq!(finished, (1..=LAYERS).collect::<Vec<_>>());
    let name = lampshade::printer::job_name::file_name_for("job-7", lampshade::slice::format::Format::Goo);
    assert_eq!(mock.journal(), expected_journal(&dir.path().join("ring.goo"), &name));
}

/// In-process: shutdown lets go at once; a new driver proves the print from the printer's status
/// and follows it to the end without downloading or starting it again.
#[test]
fn shutdown_lets_go_and_a_new_driver_proves_and_follows_the_v1_print() {
    let dir = tempfile::tempdir().unwrap();
    let (mock, spec, job_path) = v1_rig(dir.path(), SdcpFaults::default());
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (detached, proof, resumed) = rt.block_on(async {
        let job = JobFile::open("job-8", &job_path).unwrap();
        let mut d = lampshade::printer::open_driver(spec.clone()).unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (_ctl, ctl_rx) = control_channel();
        let shutdown = CancellationToken::new();
        let stop = shutdown.clone();
        tokio::spawn(async move {
            while let Some(e) = rx.recv().await {
                if matches!(&e, DriverEvent::LayerFinished(p) if p.layer == 3) {
                    stop.cancel();
                }
            }
        });
        let detached = d.print(&job, Start::Beginning, tx, ctl_rx, shutdown).await.unwrap();
        d.close().await;
        let mut d = lampshade::printer::open_driver(spec).unwrap();
        let proof = d.proof_of("job-8", None).await.unwrap();
        let next = match proof {
            lampshade::printer::driver::Proof::Holds(l) => l.map_or(0, |l| l + 1),
            _ => 0,
        };
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_ctl, ctl_rx) = control_channel();
        let resumed = d.print(&job, Start::Resume { next }, tx, ctl_rx, CancellationToken::new()).await;
        d.close().await;
        (detached, proof, resumed)
    });
    let Outcome::Detached { last_finished: Some(k) } = detached else { panic!("{detached:?}") };
    assert!(k >= 2, "{k}");
    let lampshade::printer::driver::Proof::Holds(Some(held)) = proof else { panic!("{proof:?}") };
    assert!(held >= k && held < LAYERS - 1, "{held}");
    assert_eq!(resumed.unwrap(), Outcome::Finished);
    let name = lampshade::printer::job_name::file_name_for("job-8", lampshade::slice::format::Format::Goo);
    assert_eq!(mock.journal(), expected_journal(&job_path, &name), "every layer once");
    assert_eq!(mock.chunks().len(), 1, "downloaded once: {:?}", mock.chunks());
}

/// The file server answers only the offered path, once a download reached the end no more, and
/// nothing else at all.
#[test]
fn the_file_server_serves_the_offer_once_and_404_otherwise() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("job.goo");
    std::fs::write(&file, vec![7u8; 300_000]).unwrap();
    let server = FileServer::at("127.0.0.1:0".parse().unwrap()).unwrap();
    let offer = server.offer(&file, "lampshade-x.goo").unwrap();
    let url = offer.url().to_string();
    let base = format!("http://{}", server.addr());
    let http = reqwest::blocking::Client::new();
    let status = |u: &str| http.get(u).send().unwrap().status().as_u16();
    assert_eq!(status(&format!("{base}/")), 404);
    assert_eq!(status(&format!("{base}/lampshade-x.goo")), 404);
    let path = url.strip_prefix(&base).unwrap().to_string();
    let token = path.split('/').nth(1).unwrap();
    assert_eq!(status(&format!("{base}/{}/lampshade-x.goo", "0".repeat(token.len()))), 404, "another token");
    assert_eq!(http.head(&url).send().unwrap().status().as_u16(), 200, "a HEAD does not use the offer up");
    let body = http.get(&url).send().unwrap().bytes().unwrap();
    assert_eq!(body.len(), 300_000);
    assert!(!offer.is_open());
    assert_eq!(status(&url), 404, "after the download");
    // A withdrawn offer is gone too.
    let second = server.offer(&file, "lampshade-y.goo").unwrap();
    let u2 = second.url().to_string();
    drop(second);
    assert_eq!(status(&u2), 404);
}
