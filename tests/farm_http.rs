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
        let rig = FarmRig::new(o);
        let token = rig.t.path().join("http-token");
        fs::write(&token, format!("{TOKEN}\n")).unwrap();
        let port = free_port();
        let mut cfg = fs::OpenOptions::new().append(true).open(&rig.cfg).unwrap();
        write!(cfg, "[http]\nlisten = \"127.0.0.1:{port}\"\ntoken_file = {token:?}\n").unwrap();
        let http = Client::builder().timeout(Duration::from_secs(60)).build().unwrap();
        Web { rig, base: format!("http://127.0.0.1:{port}"), http }
    }

    fn start(&self) -> Proc {
        self.rig.start()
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
        .expect("chromedriver (Debian: chromium-driver; .ci/run installs it)");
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
