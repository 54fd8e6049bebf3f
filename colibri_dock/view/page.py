"""The operator page: one self-contained HTML document (no CDN, no external file).

It polls ``/state.json`` and ``/frame.jpg`` (each ``?after=SEQ``: the server answers when there
is something newer, so a slow page just skips frames), shows the annotated camera image, a
banner (ENABLED / DISABLED / FAULT), the stage and its progress, the distance to the TEP, the
time since the last good perception, rates, the safety layer's state and its last refusal, and
says loudly when the data stops (STALE / CONNECTION LOST). It has no control: enabling and
stopping stay at the runtime's terminal.
"""

PAGE_HTML = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>ColibriDoc docking view</title>
<style>
:root { --ok:#1e9640; --bad:#c81e1e; --warn:#d98c00; --dim:#5a5a5a; --fg:#f0f0f0; --bg:#111418; }
* { box-sizing: border-box; }
body { margin:0; background:var(--bg); color:var(--fg); font:16px/1.3 system-ui, sans-serif; }
#wrap { display:flex; gap:12px; padding:10px; height:100vh; }
#left { flex:1 1 auto; display:flex; flex-direction:column; min-width:0; }
#cam { width:100%; height:auto; max-height:calc(100vh - 70px); object-fit:contain; background:#000;
       border:1px solid #333; }
#camwrap { position:relative; }
#zoom { position:absolute; top:8px; right:8px; width:240px; height:240px; border:2px solid #00c8ff;
        background-color:#000; background-repeat:no-repeat; display:none; }
#zoomlabel { position:absolute; top:8px; right:8px; width:240px; font-size:12px; color:#00c8ff; text-align:right;
             padding:2px 6px; display:none; }
#legend { font-size:14px; color:#ccc; margin-top:6px; }
#legend span { margin-right:14px; white-space:nowrap; }
.sw { display:inline-block; width:12px; height:12px; margin-right:4px; vertical-align:-1px; border-radius:2px; }
#right { flex:0 0 400px; display:flex; flex-direction:column; gap:8px; overflow:auto; }
#banner { font-size:46px; font-weight:800; text-align:center; padding:10px; border-radius:6px;
          letter-spacing:2px; background:var(--dim); }
#banner.ENABLED { background:var(--ok); } #banner.FAULT { background:var(--bad); }
#alert { font-size:24px; font-weight:700; text-align:center; padding:6px; border-radius:6px; display:none; }
#alert.show { display:block; } #alert.warn { background:var(--warn); color:#000; } #alert.bad { background:var(--bad); }
#alert.good { background:var(--ok); }
.box { background:#1d2228; border-radius:6px; padding:8px 10px; }
.label { font-size:13px; color:#aab; text-transform:uppercase; letter-spacing:1px; }
#stage { font-size:30px; font-weight:700; }
#stages { display:flex; gap:3px; margin:6px 0; }
#stages div { flex:1; font-size:11px; text-align:center; padding:3px 0; border-radius:3px;
               background:#2c333b; color:#99a; }
#stages div.past { background:#23522f; color:#cfe; }
#stages div.now { background:#2d6cdf; color:#fff; font-weight:700; }
#bar { height:10px; background:#2c333b; border-radius:5px; overflow:hidden; }
#barfill { height:100%; width:0; background:#2d6cdf; }
.grid { display:grid; grid-template-columns:1fr 1fr; gap:8px; }
.big { font-size:30px; font-weight:700; font-variant-numeric:tabular-nums; }
.small { font-size:15px; color:#ccd; }
.good { color:#5fdc7f; } .warnc { color:#ffb84d; } .badc { color:#ff6b6b; }
#conn { font-size:13px; color:#99a; }
</style></head>
<body data-frames="0" data-frame-seq="0" data-state-seq="0">
<div id="wrap">
 <div id="left">
  <div id="camwrap"><img id="cam" alt="camera image with the docking overlay">
   <div id="zoom"></div><div id="zoomlabel">x4 around the TEP</div></div>
  <div id="legend">
   <span><i class="sw" style="background:#00ff00"></i>TEP seen</span>
   <span><i class="sw" style="background:#00c8ff"></i>TEP estimate (ray target) &amp; 2&sigma;</span>
   <span><i class="sw" style="background:#ffdc00"></i>trocar axis</span>
   <span><i class="sw" style="background:#ff00ff"></i>tip seen</span>
   <span><i class="sw" style="background:#ffffff"></i>tip predicted</span>
  </div>
 </div>
 <div id="right">
  <div id="banner">NO DATA</div>
  <div id="alert"></div>
  <div class="box"><div class="label">stage</div><div id="stage">-</div>
   <div id="stages"></div><div id="bar"><div id="barfill"></div></div>
   <div id="metric" class="small">&nbsp;</div></div>
  <div class="grid">
   <div class="box"><div class="label">distance to TEP</div><div id="dist" class="big">-</div></div>
   <div class="box"><div class="label">last good perception</div><div id="since" class="big">-</div></div>
   <div class="box"><div class="label">tip speed</div><div id="speed" class="big">-</div></div>
   <div class="box"><div class="label">perception</div><div id="rate" class="big">-</div>
    <div id="lat" class="small">-</div></div>
  </div>
  <div class="box small" id="estim">-</div>
  <div class="box"><div class="label">safety layer</div><div id="safety" class="big">-</div>
   <div id="refusal" class="small">no refusal</div><div id="robot" class="small">-</div></div>
  <div id="conn">connecting...</div>
  <div class="small">View only: enable / disable and quit at the runtime's terminal (SPACE / q).</div>
 </div>
</div>
<script>
"use strict";
const STAGES = ["acquire", "align_axis", "align_xy", "approach", "insert", "done"];
const $ = (id) => document.getElementById(id);
let stateSeq = 0, frameSeq = 0, frames = 0, lastOk = 0, lastNew = 0, lastState = null;
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const fmt = (v, d, unit) => (v === null || v === undefined) ? "-" : v.toFixed(d) + (unit || "");
$("stages").innerHTML = STAGES.map((s) => `<div id="st_${s}">${s.replace("_", " ")}</div>`).join("");

function alertBox(text, cls) {
  const a = $("alert"); a.textContent = text || ""; a.className = text ? "show " + cls : "";
}

function render(s) {
  lastState = s;
  if (frames > 0) zoomTo($("cam").src);  // the inset needs both: a state may come after its frame
  document.body.dataset.stateSeq = s.seq;
  document.body.dataset.stage = s.stage;
  const b = $("banner"); b.textContent = s.banner; b.className = s.banner;
  $("stage").textContent = s.stage.replace("_", " ").toUpperCase();
  STAGES.forEach((name, i) => {
    $("st_" + name).className = i < s.stage_index ? "past" : (i === s.stage_index ? "now" : "");
  });
  $("barfill").style.width = s.stage_progress === null ? "0" : (100 * s.stage_progress).toFixed(0) + "%";
  $("metric").textContent = s.stage_metric || "\\u00a0";
  if (s.stage === "aborted") alertBox("ABORTED: " + s.reason, "bad");
  else if (s.stage === "done") alertBox("DOCKED: " + s.reason, "good");
  else if (s.paused) alertBox("PAUSED: trocar lost", "warn");
  else if (s.robot.fault || s.robot.estop) alertBox("ROBOT: " + (s.robot.fault_reason || "e-stop"), "bad");
  else alertBox("", "");
  $("dist").textContent = fmt(s.distance_mm, 2, " mm");
  const p = s.perception, since = $("since");
  since.textContent = fmt(p.since_good_s, 2, " s");
  since.className = "big " + (p.since_good_s === null ? "badc" : p.since_good_s <= 0.5 * p.stale_after_s ? "good"
    : p.since_good_s <= p.stale_after_s ? "warnc" : "badc");
  $("speed").textContent = fmt(s.speed_mm_s, 2, " mm/s");
  $("rate").textContent = fmt(p.rate_hz, 1, " Hz");
  $("lat").textContent = "latency " + fmt(p.latency_ms, 0, " ms");
  const e = s.estimate || {}, tel = s.plan || {};
  $("estim").textContent = "TEP conf " + fmt(e.confidence, 2) + "   \\u00b1" + fmt(s.tep_std_mm, 2, " mm")
    + "   axis err " + (tel.axis_err_rad === undefined ? "-" : (tel.axis_err_rad * 180 / Math.PI).toFixed(2) + " deg")
    + "   off ray " + fmt(tel.lateral_mm, 3, " mm");
  const sf = s.safety, sEl = $("safety");
  sEl.textContent = sf.fault ? "FAULT LATCHED" : (sf.estop_latched ? "E-STOP LATCHED" : "OK");
  sEl.className = "big " + (sf.fault || sf.estop_latched ? "badc" : "good");
  $("refusal").textContent = sf.last_refusal ? ("last refusal: " + sf.last_refusal.check + ": "
    + sf.last_refusal.message) : "no refusal";
  const r = s.robot;
  $("robot").textContent = `drives ${r.enabled ? "on" : "off"}, ${r.homed ? "homed" : "NOT homed"}, `
    + `${r.moving ? "moving" : "at rest"}` + (s.label ? "  \u00b7  " + s.label : "")
    + (s.trial !== null ? ", trial " + s.trial : "");
}

const ZOOM = 4, ZOOM_PX = 240;
function zoomTo(url) {
  const z = $("zoom"), g = lastState && lastState.geometry, img = $("cam");
  const c = g && (g.tep_target_px || g.tep_seen_px);
  if (!c || !img.naturalWidth) { z.style.display = "none"; $("zoomlabel").style.display = "none"; return; }
  const s = img.naturalWidth / g.width * ZOOM;
  z.style.backgroundImage = `url(${url})`;
  z.style.backgroundSize = `${img.naturalWidth * ZOOM}px auto`;
  z.style.backgroundPosition = `${ZOOM_PX / 2 - (c[0] + 0.5) * s}px ${ZOOM_PX / 2 - (c[1] + 0.5) * s}px`;
  z.style.display = "block"; $("zoomlabel").style.display = "block";
}

async function pollState() {
  for (;;) {
    try {
      const r = await fetch("/state.json?after=" + stateSeq, {cache: "no-store"});
      const s = await r.json();
      lastOk = Date.now();
      if (s.waiting) {
        $("banner").textContent = "WAITING"; $("banner").className = "";
        alertBox("no docking cycle yet: enable at the runtime's terminal (SPACE)", "warn");
        lastNew = Date.now();
      } else if (s.seq !== stateSeq) { stateSeq = s.seq; lastNew = Date.now(); render(s); }
    } catch (err) { await sleep(500); }
    await sleep(100);  // the numbers at 10 Hz: enough to read, little work for the runtime
  }
}

async function pollFrame() {
  const img = $("cam");
  for (;;) {
    try {
      const r = await fetch("/frame.jpg?after=" + frameSeq, {cache: "no-store"});
      const seq = parseInt(r.headers.get("X-Seq") || "0", 10);
      const blob = await r.blob();
      if (seq !== frameSeq || frames === 0) {
        const url = URL.createObjectURL(blob), old = img.src;
        await new Promise((ok) => { img.onload = ok; img.onerror = ok; img.src = url; });
        if (old.startsWith("blob:")) URL.revokeObjectURL(old);
        frameSeq = seq; frames += 1; zoomTo(url);
        document.body.dataset.frames = frames; document.body.dataset.frameSeq = seq;
      }
    } catch (err) { await sleep(500); }
  }
}

setInterval(() => {
  const c = $("conn");
  if (!lastOk || Date.now() - lastOk > 2000) {
    c.textContent = "CONNECTION LOST"; c.className = "badc";
    $("banner").textContent = "NO DATA"; $("banner").className = "";
  } else if (lastState && Date.now() - lastNew > 1500) {
    c.textContent = "STALE: no new cycle for " + ((Date.now() - lastNew) / 1000).toFixed(1) + " s";
    c.className = "warnc";
  } else {
    c.textContent = `live: t ${lastState ? lastState.t.toFixed(2) : "-"} s, frame ${frameSeq}`; c.className = "";
  }
}, 250);
pollState();
pollFrame();
</script>
</body></html>
"""
