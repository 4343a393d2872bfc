// The farm's page: status from GET /api/status, then live from the SSE stream /api/events;
// changes (upload, retry, cancel, pause, resume, printed, failed) POSTed with the operator's bearer token.
"use strict";

const $ = (id) => document.getElementById(id);
const tokenBox = () => $("token");

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "class") e.className = v;
    else if (k.startsWith("data-")) e.setAttribute(k, v);
    else e[k] = v;
  }
  for (const c of children) {
    if (c !== null && c !== undefined) e.append(c);
  }
  return e;
}

function hms(s) {
  s = Math.max(0, Math.round(s));
  const h = Math.floor(s / 3600), m = Math.floor(s / 60) % 60, r = s % 60;
  return `${h}:${String(m).padStart(2, "0")}:${String(r).padStart(2, "0")}`;
}

function headers() {
  const t = tokenBox().value.trim();
  return t ? { Authorization: `Bearer ${t}` } : {};
}

async function post(url, body, type) {
  const h = headers();
  if (type) h["Content-Type"] = type;
  const r = await fetch(url, { method: "POST", headers: h, body });
  let doc = {};
  try { doc = await r.json(); } catch (_) { /* a body that is not JSON */ }
  if (!r.ok) throw new Error(doc.error || `${r.status} ${r.statusText}`);
  return doc;
}

function action(label, url, cls) {
  const b = el("button", { type: "button", class: cls || "" }, label);
  b.addEventListener("click", async () => {
    b.disabled = true;
    try { await post(url); flash(`${label}: requested`); }
    catch (e) { flash(`${label}: ${e.message}`, true); }
    finally { b.disabled = false; }
  });
  return b;
}

// "Failed…": the operator's reason is asked first and becomes the job's recorded error.
function failedAction(url) {
  const b = el("button", { type: "button", class: "danger" }, "Failed…");
  b.addEventListener("click", async () => {
    const reason = (window.prompt("What went wrong at the printer?") || "").trim();
    if (!reason) return;
    b.disabled = true;
    try { await post(url, JSON.stringify({ reason }), "application/json"); flash("Failed: requested"); }
    catch (e) { flash(`Failed: ${e.message}`, true); }
    finally { b.disabled = false; }
  });
  return b;
}

function flash(text, bad) {
  const p = $("upload-result");
  p.textContent = text;
  p.className = bad ? "bad" : "good";
}

function bar(percent) {
  const p = Math.max(0, Math.min(100, percent || 0));
  const fill = el("div", { class: "fill" });
  fill.style.width = `${p}%`; // through the CSSOM: the page's policy allows no inline style
  return el("div", { class: "bar" }, fill);
}

function printerCard(p, jobs) {
  const layers = p.layers ? `layer ${(p.layer ?? -1) + 1} of ${p.layers}` : "";
  const eta = p.eta_s != null ? `ETA ${hms(p.eta_s)}` : "";
  const name = encodeURIComponent(p.name);
  const card = el("article", { class: `card printer state-${p.state}`, "data-printer": p.name },
    el("h3", {}, p.name, " ", el("span", { class: "badge" }, p.state)),
    el("p", { class: "muted" }, `${p.profile} · ${p.material}`),
    p.job ? el("p", {}, p.job) : null,
    p.job ? bar(p.percent) : null,
    p.job ? el("p", { class: "muted" }, [layers, p.percent != null ? `${p.percent.toFixed(1)} %` : "", eta].filter(Boolean).join(" · ")) : null,
    p.last_error ? el("p", { class: "bad" }, p.last_error) : null,
  );
  // A job waiting at a printer with no link cannot be paused from here.
  const waiting = jobs.some((j) => j.id === p.job && j.state === "at-printer");
  if (p.state === "printing" && !waiting) card.append(action("Pause", `/api/printers/${name}/pause`));
  if (p.state === "paused") card.append(action("Resume", `/api/printers/${name}/resume`));
  return card;
}

function jobCard(j, printers) {
  const id = encodeURIComponent(j.id);
  const on = printers.find((p) => p.job === j.id);
  const card = el("article", { class: `card job state-${j.state}`, "data-state": j.state, "data-stem": j.stem, "data-id": j.id },
    el("h3", {}, j.stem, " ", el("span", { class: "badge" }, j.state)),
    el("p", { class: "muted id" }, j.id),
  );
  if (j.preview) {
    card.append(el("a", { href: `/api/jobs/${id}/preview.png`, target: "_blank" },
      el("img", { src: `/api/jobs/${id}/preview.png?v=${j.updated}`, alt: `preview of ${j.stem}`, loading: "lazy" })));
  }
  const facts = [];
  if (j.fidelity && j.fidelity.ssim != null) facts.push(`fidelity SSIM ${j.fidelity.ssim.toFixed(2)}${j.fidelity.psnr_db != null ? `, PSNR ${j.fidelity.psnr_db.toFixed(1)} dB` : ""}`);
  if (j.layers) facts.push(`${j.layers} layers`);
  facts.push(`copies ${j.copies}`);
  if (j.printer) facts.push(`on ${j.printer}`);
  card.append(el("p", { class: "muted" }, facts.join(" · ")));
  if (j.state === "at-printer") {
    card.append(el("p", { class: "hint" }, "The job file is on the printer's drive: start it at the printer, then say how it went."));
    card.append(action("Printed", `/api/jobs/${id}/printed`), failedAction(`/api/jobs/${id}/failed`));
  } else if (on && on.layers) {
    card.append(bar(on.percent), el("p", { class: "muted" }, `layer ${(on.layer ?? -1) + 1} of ${on.layers}${on.eta_s != null ? ` · ETA ${hms(on.eta_s)}` : ""}`));
  }
  if (j.error && (j.state === "failed" || j.state === "interrupted")) {
    card.append(el("p", { class: "bad reason" }, `${j.error.stage}: ${j.error.reason}`));
    if (j.error.hint) card.append(el("p", { class: "hint" }, j.error.hint));
  }
  if (j.state === "interrupted" || j.state === "paused") card.append(action("Retry", `/api/jobs/${id}/retry`));
  if (!["done", "failed"].includes(j.state)) card.append(action("Cancel", `/api/jobs/${id}/cancel`, "danger"));
  return card;
}

function render(s) {
  const counts = Object.entries(s.by_state || {}).map(([k, v]) => `${v} ${k}`).join(", ");
  $("summary").textContent = `${s.host} · ${s.accepting ? "accepting jobs" : "stopping"} · ${counts || "no jobs"}` +
    (s.disk ? ` · ${s.disk}` : "") + (s.config_error ? ` · config reload refused: ${s.config_error}` : "");
  $("printers").replaceChildren(...s.printers.map((p) => printerCard(p, s.jobs)));
  $("jobs").replaceChildren(...s.jobs.map((j) => jobCard(j, s.printers)));
}

function connect() {
  const live = $("live");
  const es = new EventSource("/api/events");
  es.addEventListener("status", (e) => {
    live.textContent = "live";
    live.className = "badge good";
    render(JSON.parse(e.data));
  });
  es.onerror = () => { live.textContent = "reconnecting"; live.className = "badge bad"; };
}

async function upload(ev) {
  ev.preventDefault();
  const form = new FormData();
  form.append("image", $("image").files[0]);
  form.append("surface", $("surface").files[0]);
  const settings = $("settings").value.trim();
  if (settings) form.append("settings", new Blob([settings + "\n"], { type: "application/toml" }), "job.toml");
  $("upload-button").disabled = true;
  flash("uploading…");
  try {
    const r = await post("/api/jobs", form);
    flash(r.id ? `queued as ${r.id}` : `in the inbox as ${r.stem}`);
    $("upload-form").reset();
  } catch (e) {
    flash(`refused: ${e.message}`, true);
  } finally {
    $("upload-button").disabled = false;
  }
}

document.addEventListener("DOMContentLoaded", () => {
  const saved = localStorage.getItem("lampshade-token");
  if (saved) tokenBox().value = saved;
  tokenBox().addEventListener("change", () => localStorage.setItem("lampshade-token", tokenBox().value.trim()));
  $("upload-form").addEventListener("submit", upload);
  fetch("/api/status").then((r) => r.json()).then(render).catch(() => {});
  connect();
});
