//! Farm throughput: drop N small image+surface pairs at once into a running daemon with two mock
//! printers and report the time to drain the queue, the daemon's peak memory, and the latency from
//! a pair being complete (last byte written) to its job being claimed (target: settle + 0.5 s).
//!
//! Then the same N pairs over three daemons on one PostgreSQL queue (the machine's, a schema of the
//! bench's own, dropped after), two mock printers each: throughput against the local queue, and
//! from the queue's journal how long a waiting job waited for a host that could take it.
//!
//! `cargo bench --bench farm` (N = 200; `LAMPSHADE_BENCH_PAIRS=20` for a quick run;
//! `LAMPSHADE_BENCH_QUEUE=postgres://…` for another database, `none` to skip the shared run).

use lampshade::farm::spool::{read_records, JobState};
use std::fs;
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const SETTLE: f64 = 1.0;

fn unix_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64()
}

fn mock(bin: &str, link: &Path, journal: &Path) -> Child {
    let c = Command::new(bin)
        .args(["mock-printer", "--printer", "generic-4k", "--time-scale", "0", "--link"])
        .arg(link)
        .arg("--journal")
        .arg(journal)
        .stderr(Stdio::null())
        .spawn()
        .expect("mock printer");
    let t0 = Instant::now();
    while !link.exists() {
        assert!(t0.elapsed() < Duration::from_secs(10), "mock printer did not come up");
        std::thread::sleep(Duration::from_millis(20));
    }
    c
}

fn peak_rss_mb(pid: u32) -> f64 {
    let s = fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn pct(v: &[f64], p: f64) -> f64 {
    v[((v.len() - 1) as f64 * p).round() as usize]
}

const PG: &str = "postgres://postgres@127.0.0.1:5432/test";

fn pg(url: &str, sql: &str) -> Vec<tokio_postgres::Row> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let (c, conn) =
            tokio_postgres::connect(url, tokio_postgres::NoTls).await.expect("the queue's database");
        tokio::spawn(conn);
        c.query(sql, &[]).await.unwrap_or_else(|e| panic!("{sql}: {e}"))
    })
}

struct Host {
    root: std::path::PathBuf,
    daemon: Child,
    printers: Vec<Child>,
}

fn start_host(bin: &str, dir: &Path, k: usize, queue: Option<(&str, &str)>) -> Host {
    let root = dir.join(format!("spool{k}"));
    let mut printers = Vec::new();
    let mut cfg = format!(
        "stop_timeout_secs = 10\n[spool]\nroot = {root:?}\nsettle_secs = {SETTLE}\npair_timeout_secs = 60\npoll_interval_secs = 5\n\
         [generate]\ntmin = 0.8\ntmax = 2.0\ncurve = \"linear\"\ntransmission_per_mm = 0.5\nspacing_mm = 1.0\n\
         [limits]\nworkers = 2\nmemory_budget_mb = 1024\n\
         [materials.bench]\nbase = \"standard\"\nlayer_height_mm = 0.1\nbottom_layers = 1\ntransition_layers = 0\n"
    );
    if let Some((url, schema)) = queue {
        cfg += &format!("[queue]\nurl = {url:?}\nschema = {schema:?}\nhost = \"h{k}\"\nlease_secs = 10\n");
    }
    for p in 0..2 {
        let link = dir.join(format!("printer{k}-{p}"));
        printers.push(mock(bin, &link, &dir.join(format!("journal{k}-{p}.jsonl"))));
        cfg += &format!(
            "[[printer]]\nname = \"p{p}\"\nport = {link:?}\nbaud = 921600\nprofile = \"generic-4k\"\nmaterial = \"bench\"\n"
        );
    }
    let cfg_path = dir.join(format!("lampshade{k}.toml"));
    fs::write(&cfg_path, cfg).unwrap();
    let notify_path = dir.join(format!("notify{k}.sock"));
    let sock = UnixDatagram::bind(&notify_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let daemon = Command::new(bin)
        .args(["daemon", "--config"])
        .arg(&cfg_path)
        .env("NOTIFY_SOCKET", &notify_path)
        .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into()))
        .spawn()
        .unwrap();
    let mut buf = [0u8; 4096];
    loop {
        let k = sock.recv(&mut buf).expect("READY=1 from the daemon");
        if String::from_utf8_lossy(&buf[..k]).contains("READY=1") {
            break;
        }
    }
    Host { root, daemon, printers }
}

fn stop_host(mut h: Host) -> f64 {
    let peak = peak_rss_mb(h.daemon.id());
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(h.daemon.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    )
    .ok();
    let _ = h.daemon.wait();
    for p in &mut h.printers {
        let _ = p.kill();
        let _ = p.wait();
    }
    peak
}

/// Drop `n` pairs round-robin into the hosts' inboxes and wait until all are done or failed.
fn run(bin: &str, n: usize, hosts: usize, queue: Option<(&str, &str)>, stl: &[u8], png: &[u8]) {
    let t = tempfile::tempdir().unwrap();
    let started: Vec<Host> = (0..hosts).map(|k| start_host(bin, t.path(), k, queue)).collect();
    let mut complete_at = std::collections::HashMap::new();
    let t0 = Instant::now();
    for i in 0..n {
        let inbox = started[i % hosts].root.join("inbox");
        let stem = format!("pair{i:04}");
        fs::write(inbox.join(format!("{stem}.png")), png).unwrap();
        fs::write(inbox.join(format!("{stem}.stl")), stl).unwrap();
        complete_at.insert(stem, unix_now());
    }
    let dropped = t0.elapsed().as_secs_f64();
    let deadline = Duration::from_secs(1800);
    let records = |sub: &str| -> Vec<lampshade::farm::spool::JobRecord> {
        started.iter().flat_map(|h| read_records(&h.root.join(sub))).collect()
    };
    let (done, failed) = loop {
        let (d, f) = (records("done"), records("failed"));
        if d.len() + f.len() >= n {
            break (d, f);
        }
        assert!(t0.elapsed() < deadline, "queue did not drain: {} done, {} failed", d.len(), f.len());
        std::thread::sleep(Duration::from_millis(100));
    };
    let drain = t0.elapsed().as_secs_f64();
    let peaks: Vec<String> = started.into_iter().map(|h| format!("{:.0}", stop_host(h))).collect();
    let layers: u64 = done.iter().filter_map(|r| r.layers).map(u64::from).sum();
    let what = match queue {
        None => "local spool queue".to_string(),
        Some((_, schema)) => format!("PostgreSQL queue (schema {schema})"),
    };
    println!("farm bench, {what}: {n} pairs (30 mm x 6 mm shade, 32x20 photo), {hosts} host(s) x 2 mock printers (generic-4k, time scale 0), 2 workers each");
    println!("  dropped in {dropped:.2} s; drained in {drain:.1} s ({:.2} jobs/s); {} done, {} failed; {layers} layers printed", n as f64 / drain, done.len(), failed.len());
    if let Some(f) = failed.first() {
        println!("  first failure: {:?}", f.error);
    }
    println!("  daemon peak RSS (MB): {}", peaks.join(", "));
    let mut lat: Vec<f64> = done
        .iter()
        .chain(failed.iter())
        .filter_map(|r| {
            let claimed = r.history.iter().find(|h| h.state == JobState::Claimed)?.at;
            Some(claimed - complete_at.get(&r.stem)?)
        })
        .collect();
    lat.sort_by(|a, b| a.partial_cmp(b).unwrap());
    if let (None, false) = (queue, lat.is_empty()) {
        println!(
            "  claim latency after complete: min {:.3} s, median {:.3} s, p95 {:.3} s, max {:.3} s (target < settle {SETTLE} s + 0.5 s = {:.1} s: {})",
            lat[0],
            pct(&lat, 0.5),
            pct(&lat, 0.95),
            lat[lat.len() - 1],
            SETTLE + 0.5,
            if lat[lat.len() - 1] < SETTLE + 0.5 { "met" } else { "MISSED" }
        );
    }
    if let Some((url, schema)) = queue {
        // Into the queue: the submit's event against the pair's completion.
        let mut intake: Vec<f64> =
            pg(url, &format!("SELECT stem, extract(epoch FROM created_at)::float8 FROM {schema}.jobs"))
                .iter()
                .filter_map(|r| Some(r.get::<_, f64>(1) - complete_at.get(r.get::<_, &str>(0))?))
                .collect();
        intake.sort_by(|a, b| a.partial_cmp(b).unwrap());
        // A claim waits for the later of the job's submit and its host's last finished job (the
        // moment a printer there went idle): that wait is the queue's own latency.
        let mut claim: Vec<f64> = pg(
            url,
            &format!(
                "SELECT extract(epoch FROM c.at - greatest(j.created_at, coalesce((
                     SELECT max(d.at) FROM {schema}.events d
                     WHERE d.host = c.host AND d.state IN ('done', 'failed') AND d.at <= c.at), '-infinity')))::float8
                 FROM {schema}.events c JOIN {schema}.jobs j ON j.id = c.job_id WHERE c.state = 'claimed'"
            ),
        )
        .iter()
        .map(|r| r.get::<_, f64>(0))
        .collect();
        claim.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let per_host: Vec<String> =
            pg(url, &format!("SELECT host, count(*) FROM {schema}.jobs GROUP BY host ORDER BY host"))
                .iter()
                .map(|r| format!("{} {}", r.get::<_, String>(0), r.get::<_, i64>(1)))
                .collect();
        println!(
            "  complete -> in the queue: median {:.3} s, p95 {:.3} s, max {:.3} s (includes the {SETTLE} s settle)",
            pct(&intake, 0.5),
            pct(&intake, 0.95),
            intake[intake.len() - 1]
        );
        println!(
            "  claim latency (a host able to take it -> claimed): median {:.3} s, p95 {:.3} s, max {:.3} s over {} claims",
            pct(&claim, 0.5),
            pct(&claim, 0.95),
            claim[claim.len() - 1],
            claim.len()
        );
        println!("  jobs per host: {}", per_host.join(", "));
    }
}

fn main() {
    let n: usize = std::env::var("LAMPSHADE_BENCH_PAIRS").ok().and_then(|v| v.parse().ok()).unwrap_or(200);
    let bin = env!("CARGO_BIN_EXE_lampshade");
    let t = tempfile::tempdir().unwrap();
    // Inputs: a 30 mm × 6 mm open cylinder and a 32 × 20 grey ramp per pair.
    let stage = t.path().join("stage");
    fs::create_dir_all(&stage).unwrap();
    let shade = lampshade::mesh::shapes::cylinder(15.0, 6.0, 24, 2);
    lampshade::mesh::io::write_stl(&stage.join("shade.stl"), &shade).expect("write_stl");
    let img = image::GrayImage::from_fn(32, 20, |x, y| image::Luma([((x * 8 + y * 3) % 256) as u8]));
    img.save(stage.join("photo.png")).unwrap();
    let (stl, png) = (fs::read(stage.join("shade.stl")).unwrap(), fs::read(stage.join("photo.png")).unwrap());
    run(bin, n, 1, None, &stl, &png);
    let url = std::env::var("LAMPSHADE_BENCH_QUEUE").unwrap_or_else(|_| PG.into());
    if url != "none" {
        let schema = format!("bench_farm_{}", std::process::id());
        pg(&url, &format!("DROP SCHEMA IF EXISTS {schema} CASCADE"));
        run(bin, n, 3, Some((&url, &schema)), &stl, &png);
        pg(&url, &format!("DROP SCHEMA IF EXISTS {schema} CASCADE"));
    }
}
