//! The web page and REST API of the real daemon, over loopback only, with mock printers on ptys:
//! uploads print, bad uploads are refused with nothing written, operator requests work, the token
//! guards every change, sizes are capped, request paths stay inside the spool, and a headless
//! Chromium drives the page itself.

mod common;

use common::farm::{FarmOptions, FarmRig, Proc};
use reqwest::blocking::{multipart, Client};
use reqwest::StatusCode;
use serde_json::Value;
use std::fs;
use std::io::{BufRead, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const TOKEN: &str = "test-token-5b1f";

/// A rig whose daemon serves HTTP on a free loopback port with the token in a file.
struct Web {
    rig: FarmRig,
    base: String,
    http: Client,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

impl Web {
    fn new(o: FarmOptions) -> Web {
        Web::with_http(o, "")
    }

    /// A rig whose `[http]` table also has `extra` lines.
    fn with_http(o: FarmOptions, extra: &str) -> Web {
        let rig = FarmRig::new(o);
        let token = rig.t.path().join("http-token");
        fs::write(&token, format!("{TOKEN}\n")).unwrap();
        let port = free_port();
        let mut cfg = fs::OpenOptions::new().append(true).open(&rig.cfg).unwrap();
        write!(cfg, "[http]\nlisten = \"127.0.0.1:{port}\"\ntoken_file = {token:?}\n{extra}\n").unwrap();
        let http = Client::builder().timeout(Duration::from_secs(60)).build().unwrap();
        Web { rig, base: format!("http://127.0.0.1:{port}"), http }
    }

    fn start(&self) -> Proc {
        self.rig.start()
    }

    /// Start the daemon with these open-file limits.
    fn start_with_limit(&self, soft: u64, hard: u64) -> Proc {
        self.rig.start_with(|c| common::farm::limit_open_files(c, soft, hard))
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn get(&self, path: &str) -> reqwest::blocking::Response {
        self.http.get(self.url(path)).send().unwrap()
    }

    fn get_json(&self, path: &str) -> (StatusCode, Value) {
        let r = self.get(path);
        let code = r.status();
        (code, r.json().unwrap_or(Value::Null))
    }

    fn post(&self, path: &str, token: Option<&str>) -> (StatusCode, Value) {
        let mut req = self.http.post(self.url(path));
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        let r = req.send().unwrap();
        let code = r.status();
        (code, r.json().unwrap_or(Value::Null))
    }

    fn upload(&self, form: multipart::Form, token: Option<&str>) -> (StatusCode, Value) {
        let mut req = self.http.post(self.url("/api/jobs")).multipart(form);
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        let r = req.send().unwrap();
        let code = r.status();
        (code, r.json().unwrap_or(Value::Null))
    }

    /// Poll `GET /api/jobs/{id}` until `cond` holds; panic after `secs` with the last answer and log.
    fn wait_job(&self, id: &str, what: &str, secs: f64, cond: impl Fn(&Value) -> bool) -> Value {
        let t0 = Instant::now();
        loop {
            let (_, j) = self.get_json(&format!("/api/jobs/{id}"));
            if cond(&j) {
                return j;
            }
            assert!(
                t0.elapsed().as_secs_f64() < secs,
                "timed out waiting for {what}: {j:#}\nlog:\n{}",
                self.rig.log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Every file under the spool's inbox, work, done, failed and uploads folders.
    fn spool_files(&self) -> Vec<PathBuf> {
        let mut out = Vec::new();
        for sub in ["inbox", "work", "done", "failed", "uploads"] {
            walk(&self.rig.root.join(sub), &mut out);
        }
        out
    }
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(rd) = fs::read_dir(dir) else { return };
    for e in rd.filter_map(|e| e.ok()) {
        out.push(e.path());
        if e.file_type().is_ok_and(|t| t.is_dir()) {
            walk(&e.path(), out);
        }
    }
}

fn state(j: &Value) -> &str {
    j["record"]["state"].as_str().unwrap_or("")
}

fn png_bytes() -> Vec<u8> {
    let mut png = std::io::Cursor::new(Vec::new());
    image::GrayImage::from_fn(200, 150, |x, y| image::Luma([((x + y * 2) % 256) as u8]))
        .write_to(&mut png, image::ImageFormat::Png)
        .unwrap();
    png.into_inner()
}

fn stl_bytes(height_mm: f64) -> Vec<u8> {
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join("s.stl");
    lampshade::mesh::io::write_stl(&p, &lampshade::mesh::shapes::cylinder(15.0, height_mm, 32, 4)).unwrap();
    fs::read(p).unwrap()
}

fn part(bytes: Vec<u8>, name: &str) -> multipart::Part {
    multipart::Part::bytes(bytes).file_name(name.to_string())
}

fn pair(name: &str, height_mm: f64) -> multipart::Form {
    multipart::Form::new()
        .part("image", part(png_bytes(), &format!("{name}.png")))
        .part("surface", part(stl_bytes(height_mm), &format!("{name}.stl")))
}

/// Read SSE events from `url` on a thread; each `event: status` data document is sent on.
fn listen(url: String) -> std::sync::mpsc::Receiver<Value> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let client = Client::builder().timeout(None).build().unwrap();
        let Ok(r) = client.get(url).send() else { return };
        let mut event = String::new();
        for line in std::io::BufReader::new(r).lines() {
            let Ok(line) = line else { return };
            if let Some(e) = line.strip_prefix("event: ") {
                event = e.to_string();
            } else if let Some(d) = line.strip_prefix("data: ") {
                if event == "status" && tx.send(serde_json::from_str(d).unwrap()).is_err() {
                    return;
                }
            }
        }
    });
    rx
}

#[test]
fn an_uploaded_pair_prints_and_the_api_shows_it_done_with_its_preview() {
    let web = Web::new(FarmOptions::default());
    let _d = web.start();
    let events = listen(web.url("/api/events"));
    let first = events.recv_timeout(Duration::from_secs(10)).expect("a first event at once");
    assert_eq!(first["printers"][0]["name"], "p0", "{first:#}");
    // Tall enough, and a photo fine enough, for the fidelity score (SSIM needs whole 11 × 11 windows).
    let (code, body) = web.upload(pair("Anna photo", 20.0), Some(TOKEN));
    assert_eq!(code, StatusCode::CREATED, "{body:#}\n{}", web.rig.log());
    let id = body["id"].as_str().unwrap().to_string();
    assert!(id.starts_with("Anna_photo-"), "{id}");
    let j = web.wait_job(&id, "the job done", 120.0, |j| j["place"] == "done");
    assert_eq!(state(&j), "done");
    assert_eq!(j["preview"], true);
    assert!(j["report"]["layers"].as_u64().unwrap() > 0, "{j:#}");
    assert!(j["generate"]["fidelity"]["ssim"].as_f64().is_some(), "{j:#}");
    assert!(j["error"].is_null());
    // The inputs went through the inbox as a job folder: named as the upload's form fields.
    let rec = web.rig.records("done").into_iter().find(|r| r.id == id).unwrap();
    assert_eq!(rec.inputs.image.as_deref(), Some("image.png"));
    assert_eq!(rec.inputs.surface.as_deref(), Some("surface.stl"));
    web.rig.assert_printed_once(&rec);
    let r = web.get(&format!("/api/jobs/{id}/preview.png"));
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.headers()["content-type"], "image/png");
    let png = r.bytes().unwrap();
    assert_eq!(&png[..], &fs::read(web.rig.root.join("done").join(&id).join("preview.png")).unwrap()[..]);
    let sheet = image::load_from_memory(&png).unwrap();
    assert_eq!(
        (sheet.width(), sheet.height()),
        (lampshade::preview::SHEET_WIDTH, lampshade::preview::SHEET_HEIGHT)
    );
    let (code, s) = web.get_json("/api/status");
    assert_eq!(code, StatusCode::OK);
    let listed = s["jobs"].as_array().unwrap().iter().find(|j| j["id"] == id.as_str()).unwrap();
    assert_eq!(listed["state"], "done");
    assert!(listed["fidelity"]["ssim"].as_f64().unwrap() > 0.0, "{listed:#}");
    assert_eq!(s["by_state"]["done"], 1);
    assert_eq!(s["done"], 1);
    // The event stream followed the job to the end.
    let t0 = Instant::now();
    loop {
        let ev = events.recv_timeout(Duration::from_secs(10)).expect("events while the job ran");
        let done =
            ev["jobs"].as_array().unwrap().iter().any(|j| j["id"] == id.as_str() && j["state"] == "done");
        if done {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "no event showed the job done");
    }
    // Inputs are never served back.
    assert_eq!(web.get(&format!("/api/jobs/{id}/inputs/image.png")).status(), StatusCode::NOT_FOUND);
}

#[test]
fn bad_uploads_are_refused_naming_the_problem_and_nothing_is_written() {
    let web = Web::new(FarmOptions { limits: "max_image_bytes = 200000", ..FarmOptions::default() });
    let _d = web.start();
    let stl = stl_bytes(6.0);
    let mut truncated = stl.clone();
    truncated.truncate(84 + 50 * 3);
    let cases: Vec<(&str, multipart::Form, StatusCode, Vec<&str>)> = vec![
        (
            "text named .jpg",
            multipart::Form::new()
                .part("image", part(b"hello, this is not a photo\n".to_vec(), "photo.jpg"))
                .part("surface", part(stl.clone(), "shade.stl")),
            StatusCode::UNPROCESSABLE_ENTITY,
            vec!["photo.jpg", "not an image"],
        ),
        (
            "truncated STL",
            multipart::Form::new()
                .part("image", part(png_bytes(), "photo.png"))
                .part("surface", part(truncated, "shade.stl")),
            StatusCode::UNPROCESSABLE_ENTITY,
            vec!["shade.stl", "truncated", "triangles"],
        ),
        (
            "no surface",
            multipart::Form::new().part("image", part(png_bytes(), "photo.png")),
            StatusCode::BAD_REQUEST,
            vec!["lacks a surface"],
        ),
        (
            "an image not named as one",
            multipart::Form::new()
                .part("image", part(png_bytes(), "photo.gif"))
                .part("surface", part(stl.clone(), "shade.stl")),
            StatusCode::UNPROCESSABLE_ENTITY,
            vec!["photo.gif", "not named as an image"],
        ),
        (
            "settings beyond the limits",
            pair("p", 6.0).part("settings", part(b"copies = 1000\n".to_vec(), "job.toml")),
            StatusCode::UNPROCESSABLE_ENTITY,
            vec!["copies"],
        ),
        (
            "a number beyond any float in settings",
            pair("p", 6.0).part("settings", part(b"[image]\ngamma = 1e400\n".to_vec(), "job.toml")),
            StatusCode::UNPROCESSABLE_ENTITY,
            vec!["job.toml:2:9", "1e400", "out of range"],
        ),
        (
            "an oversized image",
            multipart::Form::new()
                .part("image", part(vec![0x89; 300_000], "huge.png"))
                .part("surface", part(stl.clone(), "shade.stl")),
            StatusCode::PAYLOAD_TOO_LARGE,
            vec!["huge.png", "300000 bytes", "limits.max_image_bytes"],
        ),
    ];
    for (what, form, want, words) in cases {
        let (code, body) = web.upload(form, Some(TOKEN));
        assert_eq!(code, want, "{what}: {body:#}");
        let msg = body["error"].as_str().unwrap_or_default();
        if what.starts_with("a number") {
            assert!(!msg.contains("truncated"), "{what}: {msg:?}");
        }
        for w in words {
            assert!(msg.contains(w), "{what}: {msg:?} lacks {w:?}");
        }
        assert!(web.spool_files().is_empty(), "{what}: written: {:?}", web.spool_files());
    }
    // Nothing turns up later either (a claim would come within the settle time).
    std::thread::sleep(Duration::from_secs(1));
    assert!(web.spool_files().is_empty(), "{:?}", web.spool_files());
    assert_eq!(web.get_json("/api/status").1["failed"], 0);
}

#[test]
fn every_changing_request_without_the_token_is_401_and_changes_nothing() {
    let web = Web::new(FarmOptions::default());
    let _d = web.start();
    // Reads on loopback need no token.
    assert_eq!(web.get("/api/status").status(), StatusCode::OK);
    assert_eq!(web.get("/").status(), StatusCode::OK);
    for token in [None, Some("wrong"), Some("")] {
        for path in
            ["/api/jobs/x/retry", "/api/jobs/x/cancel", "/api/printers/p0/pause", "/api/printers/p0/resume"]
        {
            let (code, body) = web.post(path, token);
            assert_eq!(code, StatusCode::UNAUTHORIZED, "{path} with {token:?}: {body:#}");
        }
        // A small body: the 401 comes before the body is read, and a client still sending a large
        // one may see the connection close before it reads the answer.
        let small = multipart::Form::new()
            .part("image", part(b"\x89PNG".to_vec(), "sneaky.png"))
            .part("surface", part(b"solid s\nendsolid s\n".to_vec(), "sneaky.stl"));
        let (code, _) = web.upload(small, token);
        assert_eq!(code, StatusCode::UNAUTHORIZED, "upload with {token:?}");
    }
    // Basic (the browser's prompt) is for reads only, never for changes.
    let r = web.http.post(web.url("/api/printers/p0/pause")).basic_auth("op", Some(TOKEN)).send().unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    std::thread::sleep(Duration::from_millis(800));
    assert!(web.spool_files().is_empty(), "{:?}", web.spool_files());
    // With the token the same requests get past the check (and say why they do not apply).
    let (code, body) = web.post("/api/printers/p0/pause", Some(TOKEN));
    assert_eq!(code, StatusCode::CONFLICT, "{body:#}");
    assert!(body["error"].as_str().unwrap().contains("has no job"), "{body:#}");
    let (code, _) = web.post("/api/jobs/x/retry", Some(TOKEN));
    assert_eq!(code, StatusCode::NOT_FOUND);
    // The scheme's name is case-insensitive (RFC 9110 §11.1); the token is not.
    for scheme in ["bearer", "BEARER", "bEaReR"] {
        let r = web
            .http
            .post(web.url("/api/printers/p0/pause"))
            .header("Authorization", format!("{scheme} {TOKEN}"))
            .send()
            .unwrap();
        assert_eq!(r.status(), StatusCode::CONFLICT, "{scheme}: {:?}", r.text());
    }
    let r = web
        .http
        .post(web.url("/api/printers/p0/pause"))
        .header("Authorization", format!("bearer {}", TOKEN.to_uppercase()))
        .send()
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
}

/// A raw request line, for paths a client library would normalise before sending.
fn raw_get(base: &str, path: &str) -> u16 {
    let addr = base.trim_start_matches("http://");
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").unwrap();
    let mut text = String::new();
    let _ = s.read_to_string(&mut text);
    text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0)
}

#[test]
fn request_paths_cannot_leave_the_spool() {
    let web = Web::new(FarmOptions::default());
    let _d = web.start();
    let outside = tempfile::tempdir().unwrap();
    fs::write(outside.path().join("preview.png"), png_bytes()).unwrap();
    fs::write(outside.path().join("state.json"), b"{\"secret\": 1}").unwrap();
    // A job folder that is a link out of the spool, and a real one whose preview is such a link.
    std::os::unix::fs::symlink(outside.path(), web.rig.root.join("done").join("evil")).unwrap();
    let half = web.rig.root.join("done").join("half");
    fs::create_dir(&half).unwrap();
    std::os::unix::fs::symlink(outside.path().join("preview.png"), half.join("preview.png")).unwrap();
    std::os::unix::fs::symlink(outside.path().join("state.json"), half.join("state.json")).unwrap();
    for path in
        ["/api/jobs/evil", "/api/jobs/evil/preview.png", "/api/jobs/half/preview.png", "/api/jobs/half"]
    {
        let r = web.get(path);
        let code = r.status();
        let text = r.text().unwrap();
        assert!(code.is_client_error(), "{path}: {code} {text}");
        assert!(!text.contains("secret"), "{path}: {text}");
    }
    for path in ["/api/jobs/..%2F..%2Fetc", "/api/jobs/..%2Fdone%2Fhalf/preview.png", "/api/jobs/.hidden"] {
        assert_eq!(web.get(path).status(), StatusCode::BAD_REQUEST, "{path}");
    }
    for path in ["/api/jobs/../../etc/passwd", "/api/jobs/../done/evil/preview.png", "/../../etc/passwd"] {
        let code = raw_get(&web.base, path);
        assert!((400..500).contains(&code), "{path}: {code}");
    }
    for path in ["/api/jobs/..%2Fx/retry", "/api/jobs/%2Etmp/cancel"] {
        assert_eq!(web.post(path, Some(TOKEN)).0, StatusCode::BAD_REQUEST, "{path}");
    }
    for path in ["/api/printers/..%2F..%2Fp0/pause", "/api/printers/nope/resume"] {
        assert_eq!(web.post(path, Some(TOKEN)).0, StatusCode::NOT_FOUND, "{path}");
    }
    assert!(!web.rig.root.join("retry").exists() && !outside.path().join("cancel").exists());
}

#[test]
fn pause_retry_resume_and_cancel_work_through_the_api() {
    // A slow printer, so the print is still running while the requests arrive.
    let web = Web::new(FarmOptions { time_scale: 0.05, ..FarmOptions::default() });
    let _d = web.start();
    let (code, body) = web.upload(pair("held", 8.0), Some(TOKEN));
    assert_eq!(code, StatusCode::CREATED, "{body:#}");
    let id = body["id"].as_str().unwrap().to_string();
    web.wait_job(&id, "printing", 120.0, |j| state(j) == "printing");
    let (code, body) = web.post("/api/printers/p0/pause", Some(TOKEN));
    assert_eq!(code, StatusCode::OK, "{body:#}");
    assert_eq!(body["id"], id.as_str());
    web.wait_job(&id, "paused", 30.0, |j| state(j) == "paused");
    let (_, s) = web.get_json("/api/status");
    assert_eq!(s["printers"][0]["state"], "paused", "{s:#}");
    let paused_at = web.rig.printed(&id).len();
    std::thread::sleep(Duration::from_secs(1));
    assert!(web.rig.printed(&id).len() <= paused_at + 1, "the printer went on while paused");
    // Retry of a paused print goes on with the part on the plate.
    let (code, body) = web.post(&format!("/api/jobs/{id}/retry"), Some(TOKEN));
    assert_eq!(code, StatusCode::OK, "{body:#}");
    web.wait_job(&id, "printing again", 30.0, |j| state(j) == "printing");
    web.post("/api/printers/p0/pause", Some(TOKEN));
    web.wait_job(&id, "paused again", 30.0, |j| state(j) == "paused");
    let (code, body) = web.post("/api/printers/p0/resume", Some(TOKEN));
    assert_eq!(code, StatusCode::OK, "{body:#}");
    web.wait_job(&id, "done", 180.0, |j| j["place"] == "done");
    web.rig.assert_printed_once(&web.rig.records("done").into_iter().find(|r| r.id == id).unwrap());
    let (code, body) = web.post(&format!("/api/jobs/{id}/retry"), Some(TOKEN));
    assert_eq!(code, StatusCode::CONFLICT, "a finished job: {body:#}");
    // Cancel mid-print: the print stops and the job fails, saying who stopped it.
    let (code, body) = web.upload(pair("dropped", 8.0), Some(TOKEN));
    assert_eq!(code, StatusCode::CREATED, "{body:#}");
    let id = body["id"].as_str().unwrap().to_string();
    web.wait_job(&id, "printing", 120.0, |j| state(j) == "printing");
    let (code, body) = web.post(&format!("/api/jobs/{id}/cancel"), Some(TOKEN));
    assert_eq!(code, StatusCode::OK, "{body:#}");
    let j = web.wait_job(&id, "failed", 30.0, |j| j["place"] == "failed");
    assert!(j["error"]["reason"].as_str().unwrap().contains("stopped by the operator"), "{j:#}");
    let (_, s) = web.get_json("/api/status");
    let listed = s["jobs"].as_array().unwrap().iter().find(|j| j["id"] == id.as_str()).unwrap();
    assert_eq!(listed["state"], "failed");
    assert!(listed["error"]["hint"].as_str().is_some_and(|h| !h.is_empty()), "{listed:#}");
}

#[test]
fn listening_beyond_loopback_without_a_token_refuses_to_start() {
    let t = tempfile::tempdir().unwrap();
    let cfg = t.path().join("l.toml");
    // TEST-NET-1: never bound, the check comes first.
    let text = format!("[spool]\nroot = {:?}\n[http]\nlisten = \"192.0.2.1:8420\"\n", t.path().join("spool"));
    fs::write(&cfg, text).unwrap();
    let mut child = std::process::Command::new(common::BIN)
        .args(["daemon", "--config"])
        .arg(&cfg)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(15) {
            let _ = child.kill();
            panic!("the daemon started beyond loopback without a token");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut err = String::new();
    child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    assert!(!status.success());
    assert!(err.contains("192.0.2.1:8420") && err.contains("token_file"), "{err}");
}

/// chromedriver on a free loopback port, killed on drop.
struct Driver(#[allow(dead_code)] Proc, u16);

fn start_chromedriver() -> Driver {
    let port = free_port();
    let child = std::process::Command::new("chromedriver")
        .arg(format!("--port={port}"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("chromedriver (Debian: chromium-driver; scripts/test installs it)");
    let d = Driver(Proc(child), port);
    let t0 = Instant::now();
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(t0.elapsed() < Duration::from_secs(20), "chromedriver did not listen");
        std::thread::sleep(Duration::from_millis(50));
    }
    d
}

#[test]
fn a_browser_uploads_a_pair_through_the_page_and_sees_it_done() {
    use fantoccini::{ClientBuilder, Locator};
    let web = Web::new(FarmOptions::default());
    let _d = web.start();
    let files = tempfile::tempdir().unwrap();
    let (img, stl) = (files.path().join("astronaut.png"), files.path().join("cylinder.stl"));
    fs::write(&img, png_bytes()).unwrap();
    fs::write(&stl, stl_bytes(20.0)).unwrap();
    let driver = start_chromedriver();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let shot = rt.block_on(async {
        let mut options = serde_json::json!({
            // --no-sandbox: CI runs as root, where Chromium's sandbox will not start.
            "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                     "--window-size=1280,1500"],
        });
        if Path::new("/usr/bin/chromium").exists() {
            options["binary"] = "/usr/bin/chromium".into();
        }
        let mut caps = serde_json::Map::new();
        caps.insert("goog:chromeOptions".into(), options);
        let c = ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
            .capabilities(caps)
            .connect(&format!("http://127.0.0.1:{}", driver.1))
            .await
            .expect("a Chromium session");
        c.goto(&web.url("/")).await.unwrap();
        c.wait()
            .at_most(Duration::from_secs(20))
            .for_element(Locator::Css("article.printer[data-printer='p0']"))
            .await
            .expect("the page shows the printer");
        c.find(Locator::Id("token")).await.unwrap().send_keys(TOKEN).await.unwrap();
        c.find(Locator::Id("image")).await.unwrap().send_keys(img.to_str().unwrap()).await.unwrap();
        c.find(Locator::Id("surface")).await.unwrap().send_keys(stl.to_str().unwrap()).await.unwrap();
        c.find(Locator::Id("upload-button")).await.unwrap().click().await.unwrap();
        let shown = "article.job[data-state='done'][data-stem^='astronaut-'] img";
        c.wait()
            .at_most(Duration::from_secs(150))
            .for_element(Locator::Css(shown))
            .await
            .expect("the job reaches done on the page, with its preview");
        // The preview image has loaded (its natural width is the sheet's).
        let t0 = Instant::now();
        loop {
            let script = format!("return document.querySelector(\"{shown}\").naturalWidth");
            let w = c.execute(&script, vec![]).await.unwrap();
            if w.as_u64() == Some(lampshade::preview::SHEET_WIDTH as u64) {
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(20), "the preview did not load: {w}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let result = c.find(Locator::Id("upload-result")).await.unwrap().text().await.unwrap();
        assert!(result.starts_with("queued as astronaut-"), "{result}");
        let card =
            c.find(Locator::Css("article.job[data-state='done']")).await.unwrap().text().await.unwrap();
        assert!(card.contains("fidelity SSIM"), "{card}");
        let live = c.find(Locator::Id("live")).await.unwrap().text().await.unwrap();
        assert_eq!(live, "live", "the event stream is connected");
        let shot = c.screenshot().await.unwrap();
        c.close().await.unwrap();
        shot
    });
    let img = image::load_from_memory(&shot).unwrap();
    assert!(img.width() >= 1000, "{}", img.width());
    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/dashboard.png");
    fs::write(&out, &shot).unwrap();
    assert_eq!(web.rig.records("done").len(), 1);
    web.rig.assert_printed_once(&web.rig.records("done")[0]);
}

/// Connect to `addr` from the loopback address `from` (all of 127/8 is this host), or from any
/// address when `None`.
fn connect_from(from: Option<std::net::Ipv4Addr>, addr: std::net::SocketAddr) -> std::io::Result<TcpStream> {
    let Some(ip) = from else { return TcpStream::connect_timeout(&addr, Duration::from_secs(2)) };
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async {
        let s = tokio::net::TcpSocket::new_v4()?;
        s.bind((ip, 0).into())?;
        let c = tokio::time::timeout(Duration::from_secs(2), s.connect(addr))
            .await
            .map_err(|_| std::io::Error::from(std::io::ErrorKind::TimedOut))??;
        let c = c.into_std()?;
        c.set_nonblocking(false)?;
        Ok(c)
    })
}

/// The head of a request that never ends: a client that does not finish its headers.
const SLOW_HEAD: &[u8] = b"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ";

/// Whether the server has closed (or answered and closed) `s`, looking without waiting.
fn closed(s: &TcpStream) -> bool {
    s.set_nonblocking(true).unwrap();
    let mut b = [0u8; 1];
    let gone = !matches!(s.peek(&mut b), Err(e) if e.kind() == std::io::ErrorKind::WouldBlock);
    s.set_nonblocking(false).unwrap();
    gone
}

/// Whether an event stream is still open: what has come is read, without waiting for more.
fn still_open(mut s: &TcpStream) -> bool {
    s.set_nonblocking(true).unwrap();
    let mut buf = [0u8; 4096];
    let open = loop {
        match s.read(&mut buf) {
            Ok(0) => break false,
            Ok(_) => continue,
            Err(e) => break e.kind() == std::io::ErrorKind::WouldBlock,
        }
    };
    s.set_nonblocking(false).unwrap();
    open
}

/// Whether `s` is closed within `secs` (reading waits for it).
fn closed_within(s: &mut TcpStream, secs: f64) -> bool {
    s.set_read_timeout(Some(Duration::from_secs_f64(secs))).unwrap();
    let mut sink = Vec::new();
    match s.read_to_end(&mut sink) {
        Ok(_) => true,
        Err(e) => !matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut),
    }
}

/// A raw `GET path` with `Connection: close` from `from`: the status code, or `None` when the
/// connection is refused or closed without an answer.
fn raw_status(from: Option<std::net::Ipv4Addr>, addr: std::net::SocketAddr, path: &str) -> Option<u16> {
    let mut s = connect_from(from, addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").ok()?;
    let mut text = String::new();
    let _ = s.read_to_string(&mut text);
    text.split_whitespace().nth(1).and_then(|c| c.parse().ok())
}

/// An event stream held open on a raw connection from `from`, once its first event has come.
fn raw_events(from: Option<std::net::Ipv4Addr>, addr: std::net::SocketAddr) -> Option<TcpStream> {
    let mut s = connect_from(from, addr).ok()?;
    write!(s, "GET /api/events HTTP/1.1\r\nHost: {addr}\r\n\r\n").ok()?;
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut seen = Vec::new();
    let mut buf = [0u8; 4096];
    while !String::from_utf8_lossy(&seen).contains("event: status") {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => return None,
            Ok(n) => seen.extend_from_slice(&buf[..n]),
        }
    }
    Some(s)
}

/// Clients that keep `n` connections open that never finish their headers, opening a new one
/// for each the server closes (checked once a second), until stopped.
struct Flood {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<u64>>,
}

impl Flood {
    fn start(addr: std::net::SocketAddr, n: usize) -> Flood {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let halt = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut socks: Vec<Option<TcpStream>> = (0..n).map(|_| None).collect();
            let mut opened = 0u64;
            while !halt.load(std::sync::atomic::Ordering::Relaxed) {
                for s in socks.iter_mut() {
                    if s.as_ref().is_some_and(|s| !closed(s)) {
                        continue;
                    }
                    *s = TcpStream::connect_timeout(&addr, Duration::from_millis(500)).ok().map(|mut c| {
                        let _ = c.write_all(SLOW_HEAD);
                        c
                    });
                    opened += 1;
                }
                std::thread::sleep(Duration::from_secs(1));
            }
            opened
        });
        Flood { stop, thread: Some(thread) }
    }

    /// Stop and close every connection; how many were opened in all.
    fn stop(&mut self) -> u64 {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.thread.take().map_or(0, |t| t.join().unwrap())
    }
}

impl Drop for Flood {
    fn drop(&mut self) {
        self.stop();
    }
}

#[test]
fn slow_clients_without_a_token_cannot_stop_the_farm() {
    common::farm::raise_own_open_files();
    let web = Web::new(FarmOptions { time_scale: 0.02, ..FarmOptions::default() });
    // systemd's default limit, and no room to raise it: the daemon must live within 1 024.
    let d = web.start_with_limit(1024, 1024);
    let pid = d.0.id();
    let addr: std::net::SocketAddr = web.base.trim_start_matches("http://").parse().unwrap();
    // Event streams opened before the flood go on through it.
    let streams: Vec<_> = (0..10).map(|_| listen(web.url("/api/events"))).collect();
    for s in &streams {
        s.recv_timeout(Duration::from_secs(10)).expect("a first event");
    }
    let mut flood = Flood::start(addr, 1100);
    std::thread::sleep(Duration::from_secs(3));
    web.rig.drop_pair("flooded", 6.0, false);
    let fresh = Client::builder().timeout(Duration::from_secs(10)).pool_max_idle_per_host(0).build().unwrap();
    let (mut answers, mut most_fds) = (0, 0);
    let t0 = Instant::now();
    while web.rig.records("done").is_empty() {
        most_fds = most_fds.max(common::farm::open_files(pid));
        let r = fresh.get(web.url("/api/status")).send();
        assert!(
            r.as_ref().is_ok_and(|r| r.status() == StatusCode::OK),
            "/api/status during the flood: {r:?}\nlog:\n{}",
            web.rig.log()
        );
        answers += 1;
        assert!(
            t0.elapsed() < Duration::from_secs(150),
            "the pair was not printed during the flood\nwork: {:#?}\nlog:\n{}",
            web.rig.records("work"),
            web.rig.log()
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    let opened = flood.stop();
    eprintln!(
        "flood: {opened} slow connections opened in {:.0} s; the daemon held at most {most_fds} \
         descriptors; /api/status answered {answers} times",
        t0.elapsed().as_secs_f64()
    );
    let rec = web.rig.records("done").remove(0);
    assert_eq!(rec.stem, "flooded");
    web.rig.assert_printed_once(&rec);
    let log = web.rig.log();
    assert!(
        !rec.history.iter().any(|t| t.state == lampshade::farm::spool::JobState::Paused),
        "the print paused: {:#?}",
        rec.history
    );
    assert!(!log.contains("pausing") && !log.contains("Too many open files"), "{log}");
    // status.json kept being written.
    web.rig.wait_for("status.json to count the job done", 10.0, |r| r.status()["done"] == 1);
    // The flood was real: the daemon held hundreds of its connections, and stayed below its limit.
    assert!(opened >= 1100 && most_fds > 300 && most_fds < 1024, "opened {opened}, fds {most_fds}");
    assert!(answers > 0);
    // The event streams saw the job done.
    let done = |ev: &Value| {
        ev["jobs"]
            .as_array()
            .is_some_and(|j| j.iter().any(|j| j["id"] == rec.id.as_str() && j["state"] == "done"))
    };
    for s in &streams {
        let t = Instant::now();
        let mut saw = false;
        while !saw && t.elapsed() < Duration::from_secs(10) {
            match s.recv_timeout(Duration::from_secs(1)) {
                Ok(ev) => saw = done(&ev),
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(_) => break,
            }
        }
        assert!(saw, "an event stream stopped during the flood");
    }
}

#[test]
fn connection_caps_count_event_streams_and_shed_slow_clients_first() {
    let web =
        Web::with_http(FarmOptions::default(), "max_connections = 6\nmax_connections_per_address = 4\n");
    let _d = web.start();
    let addr: std::net::SocketAddr = web.base.trim_start_matches("http://").parse().unwrap();
    let (a, b, c) = ([127, 0, 0, 1].into(), [127, 0, 0, 2].into(), [127, 0, 0, 3].into());
    let mut from_a: Vec<TcpStream> =
        (0..4).map(|_| raw_events(Some(a), addr).expect("an event stream")).collect();
    // The address has its four, all busy: a fifth is refused, another address is not.
    assert_eq!(raw_status(Some(a), addr, "/api/status"), None, "a fifth connection from one address");
    let from_b: Vec<TcpStream> =
        (0..2).map(|_| raw_events(Some(b), addr).expect("an event stream")).collect();
    // Six in all, all busy: a seventh from a third address is refused.
    assert_eq!(raw_status(Some(c), addr, "/api/status"), None, "a seventh connection in all");
    // One stream closed frees its place.
    drop(from_a.pop());
    std::thread::sleep(Duration::from_millis(300));
    let mut slow = connect_from(Some(a), addr).unwrap();
    slow.write_all(SLOW_HEAD).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    assert!(!closed(&slow), "a slow client within the caps is kept (for now)");
    // At the cap again, a new client from that address takes the slow client's place.
    assert_eq!(raw_status(Some(a), addr, "/api/status"), Some(200));
    assert!(closed_within(&mut slow, 5.0), "the slow client was not shed");
    for s in from_a.iter().chain(&from_b) {
        assert!(still_open(s), "an event stream was shed");
    }
}

#[test]
fn slow_headers_and_bodies_time_out() {
    let web = Web::with_http(FarmOptions::default(), "header_timeout_secs = 1.0\nbody_timeout_secs = 1.0\n");
    let _d = web.start();
    let addr: std::net::SocketAddr = web.base.trim_start_matches("http://").parse().unwrap();
    let mut silent = TcpStream::connect(addr).unwrap();
    let mut slow = TcpStream::connect(addr).unwrap();
    slow.write_all(SLOW_HEAD).unwrap();
    assert!(closed_within(&mut slow, 6.0), "a client that never finishes its headers stays connected");
    assert!(closed_within(&mut silent, 6.0), "a client that sends nothing stays connected");
    // A keep-alive connection idle after its answer is closed the same way.
    let mut idle = TcpStream::connect(addr).unwrap();
    write!(idle, "GET /api/status HTTP/1.1\r\nHost: {addr}\r\n\r\n").unwrap();
    idle.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut buf = [0u8; 512];
    assert!(idle.read(&mut buf).unwrap() > 0);
    assert!(closed_within(&mut idle, 6.0), "an idle keep-alive connection stays connected");
    // An upload whose body stops part way.
    let mut up = TcpStream::connect(addr).unwrap();
    write!(
        up,
        "POST /api/jobs HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {TOKEN}\r\n\
         Content-Type: multipart/form-data; boundary=XyZ\r\nContent-Length: 100000\r\n\r\n\
         --XyZ\r\nContent-Disposition: form-data; name=\"image\"; filename=\"a.png\"\r\n\r\n\x7f"
    )
    .unwrap();
    up.set_read_timeout(Some(Duration::from_secs(8))).unwrap();
    let mut answer = String::new();
    let t0 = Instant::now();
    let r = up.read_to_string(&mut answer);
    assert!(
        t0.elapsed() < Duration::from_secs(7)
            && !matches!(&r, Err(e) if e.kind() == std::io::ErrorKind::WouldBlock),
        "an upload whose body stalls is kept waiting: {r:?} {answer}"
    );
    if let Some(code) = answer.split_whitespace().nth(1) {
        assert!(code.starts_with('4'), "{answer}");
    }
    std::thread::sleep(Duration::from_millis(500));
    assert!(web.spool_files().is_empty(), "{:?}", web.spool_files());
}

/// The samples of `text` as a Prometheus text parser nobody here wrote reads them.
fn scrape(text: &str) -> prometheus_parse::Scrape {
    prometheus_parse::Scrape::parse(text.lines().map(|l| Ok(l.to_string()))).expect("Prometheus text parses")
}

/// The value of the one sample `name` with these labels.
fn sample(s: &prometheus_parse::Scrape, name: &str, labels: &[(&str, &str)]) -> f64 {
    use prometheus_parse::Value;
    let found: Vec<_> = s
        .samples
        .iter()
        .filter(|x| x.metric == name && labels.iter().all(|(k, v)| x.labels.get(k) == Some(*v)))
        .collect();
    assert_eq!(found.len(), 1, "one {name}{labels:?} among {:#?}", s.samples);
    match &found[0].value {
        Value::Counter(v) | Value::Gauge(v) | Value::Untyped(v) => *v,
        Value::Histogram(h) => h.iter().map(|b| b.count).fold(0.0, f64::max),
        Value::Summary(_) => panic!("{name} is a summary"),
    }
}

#[test]
fn metrics_count_a_printed_job_and_a_failed_one_as_prometheus_reads_them() {
    let web = Web::new(FarmOptions::default());
    let _d = web.start();
    let r = web.get("/metrics");
    assert_eq!(r.status(), StatusCode::OK);
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("application/openmetrics-text"));
    let s = scrape(&r.text().unwrap());
    for st in ["printing", "idle"] {
        assert!(sample(&s, "lampshade_printers", &[("state", st)]) <= 1.0);
    }
    assert_eq!(sample(&s, "lampshade_queue_depth", &[]), 0.0);

    let (code, body) = web.upload(pair("Anna photo", 12.0), Some(TOKEN));
    assert_eq!(code, StatusCode::CREATED, "{body:#}\n{}", web.rig.log());
    let id = body["id"].as_str().unwrap().to_string();
    // While it prints, its printer's layer is in the exposition and within the job's layers.
    let t0 = Instant::now();
    loop {
        let s = scrape(&web.get("/metrics").text().unwrap());
        let on = s.samples.iter().find(|x| x.metric == "lampshade_printer_layer");
        if let Some(x) = on {
            let layer = match x.value {
                prometheus_parse::Value::Gauge(v) => v,
                ref v => panic!("printer_layer is {v:?}"),
            };
            let layers = sample(&s, "lampshade_printer_layers", &[("printer", "p0")]);
            assert!(layer >= 1.0 && layer <= layers, "layer {layer} of {layers}");
            assert_eq!(
                sample(&s, "lampshade_printer_state", &[("printer", "p0"), ("state", "printing")]),
                1.0
            );
            assert_eq!(sample(&s, "lampshade_jobs", &[("state", "printing")]), 1.0);
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "never seen printing\n{}", web.rig.log());
        std::thread::sleep(Duration::from_millis(50));
    }
    web.wait_job(&id, "the job done", 120.0, |j| j["place"] == "done");
    web.rig.drop_pair("broken", 12.0, true);
    web.rig.wait_for("the broken pair failed", 60.0, |r| !r.records("failed").is_empty());
    let failed = &web.rig.records("failed")[0];
    let stage = failed.error.as_ref().expect("a failed job says why").stage.as_str().to_string();

    let s = scrape(&web.get("/metrics").text().unwrap());
    assert_eq!(sample(&s, "lampshade_jobs_finished_total", &[("outcome", "done")]), 1.0);
    assert_eq!(sample(&s, "lampshade_jobs_finished_total", &[("outcome", "failed")]), 1.0);
    assert_eq!(sample(&s, "lampshade_failures_total", &[("stage", &stage)]), 1.0);
    // One generate and one slice observed: each histogram's +Inf bucket holds one.
    assert_eq!(sample(&s, "lampshade_generate_seconds", &[]), 1.0);
    assert_eq!(sample(&s, "lampshade_slice_seconds", &[]), 1.0);
    assert_eq!(sample(&s, "lampshade_printers", &[("state", "idle")]), 1.0);
    assert!(s.samples.iter().all(|x| x.metric != "lampshade_printer_layer"), "no layer once idle");
}
