// HPPG labelling page: shows a leased pair, sends the choice (keys 1-4 or buttons), loads the next pair.
// The label id is made once per pair and resent until the service acks it, so a label is stored once.
"use strict";
const KEYS = { "1": "left", "2": "right", "3": "equal", "4": "incomparable" };
const state = { pair: null, labelId: null, shownAt: 0, busy: false, sent: 0, lastAck: null };
window.hppgState = state;   // for the browser test and for curious labellers

// the labeller's token travels in the address' fragment (never in a request line) and goes with every API call
const TOKEN = new URLSearchParams(location.hash.slice(1)).get("token") || "";
const API_HEADERS = { "Content-Type": "application/json", "X-HPPG-Token": TOKEN };
const $ = (id) => document.getElementById(id);
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

function newLabelId() {
  if (window.crypto && crypto.randomUUID) return crypto.randomUUID().replace(/-/g, "");
  let s = ""; for (let i = 0; i < 32; i++) s += Math.floor(Math.random() * 16).toString(16); return s;
}

function banner(text, kind) {
  const b = $("banner");
  if (!text) { b.className = "banner hidden"; b.textContent = ""; return; }
  b.className = "banner " + kind; b.textContent = text;
}

function setButtons(enabled) {
  document.querySelectorAll("#choices button").forEach((b) => { b.disabled = !enabled; });
}

function progress(d) {
  if (d.labelled !== undefined) $("labelled").textContent = d.labelled;
  if (d.waiting !== undefined) $("waiting").textContent = d.waiting;
  if (d.labeller) $("labeller").textContent = "you are " + d.labeller;
  if (d.task_text) $("task").textContent = d.task_text;
}

function fitVideo(v) {   // viewing resolution; small clips are scaled up by a whole factor
  const scale = Math.max(1, Math.floor(320 / Math.max(v.videoWidth, 1)));
  v.width = v.videoWidth * scale; v.height = v.videoHeight * scale;
}

function showPair(d) {
  state.pair = d; state.labelId = newLabelId(); state.shownAt = performance.now();
  for (const side of ["left", "right"]) {
    const v = $(side);
    v.onloadedmetadata = () => fitVideo(v);
    v.src = d[side + "_url"];
    v.play().catch(() => {});
  }
  if (d.evaluation) banner("Evaluation round: you are comparing two agents; this answer does not train the reward model.", "info");
  else banner("", "");
  setButtons(true);
}

async function loadPair() {
  setButtons(false);
  for (;;) {
    let d;
    try {
      const r = await fetch("/api/pair", { method: "POST", cache: "no-store", headers: API_HEADERS, body: "{}" });
      d = await r.json();
    } catch (e) {
      d = { status: "unreachable", message: "the local labelling client (launch.py label) is not running" };
    }
    progress(d);
    if (d.status === "ok") { showPair(d); return; }
    if (d.status === "unreachable") banner("Cannot reach the preference service: " + d.message, "error");
    else banner("Waiting for clips: " + (d.message || "no pair is ready yet"), "info");
    await sleep(2000);
  }
}

async function choose(choice) {
  if (!state.pair || state.busy) return;
  state.busy = true; setButtons(false);
  const body = JSON.stringify({
    label_id: state.labelId, pair_id: state.pair.pair_id, lease_id: state.pair.lease_id, choice: choice,
    time_taken_s: (performance.now() - state.shownAt) / 1000,
  });
  state.sent += 1;
  for (;;) {
    let d;
    try {
      const r = await fetch("/api/label", { method: "POST", headers: API_HEADERS, body });
      d = await r.json();
    } catch (e) {
      d = { status: "unreachable", message: "the local labelling client is not running" };
    }
    state.lastAck = d;
    if (d.status === "stored" || d.status === "duplicate") { banner("", ""); break; }
    if (d.status === "error") { banner("Label not stored: " + d.message, "error"); await sleep(1500); break; }
    banner("Saving your label: " + d.message + " (retrying)", "error");
    await sleep(2000);
  }
  state.pair = null; state.busy = false;
  loadPair();
}

document.addEventListener("keydown", (e) => {
  if (e.repeat || e.ctrlKey || e.metaKey || e.altKey) return;
  if (KEYS[e.key]) { e.preventDefault(); choose(KEYS[e.key]); }
});
document.querySelectorAll("#choices button").forEach((b) => b.addEventListener("click", () => choose(b.dataset.choice)));
loadPair();
