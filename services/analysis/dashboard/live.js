// The Live panel: the newest frame, semantic map and reconstruction, the steering of the
// last 30 s of sim time, the drive's metrics, who is on the bus, and the remapping switch.

import { clear, put, show, showError } from "./api.js";
import { byId, el, num, renderLegend } from "./dom.js";
import { emit, on, shared } from "./shared.js";

const WINDOW_S = 30; // sim seconds of steering the plot keeps
const QUIET_S = 5; // an open stream without an event for this long is reported as quiet
const RETRY_S = 5; // a stream the browser gave up on is opened again after this
const LINES = {
  expert: { color: "#1f5fbf", dash: [] },
  learned: { color: "#d35400", dash: [8, 5] },
  applied: { color: "#1e1e1e", dash: [2, 4] },
};

const series = { expert: [], learned: [], applied: [] };
let lastEventAt = 0; // performance.now() of the newest event
let lastEvent = null;
let activeRemapping = null;
let remappingChosen = false; // the user picked a table in the switch: keep it

function addPoint(name, t, value, seq) {
  if (typeof t !== "number" || typeof value !== "number") return;
  const points = series[name];
  const last = points[points.length - 1];
  if (last && last.seq === seq) return;
  if (last && t < last.t - 1) {
    // sim time went back (a new episode or a restarted simulator): start the plot afresh
    for (const key of Object.keys(series)) series[key].length = 0;
  }
  points.push({ t, v: value, seq });
}

function newestTime() {
  let newest = -Infinity;
  for (const points of Object.values(series)) {
    if (points.length) newest = Math.max(newest, points[points.length - 1].t);
  }
  return newest;
}

function prune(newest) {
  for (const points of Object.values(series)) {
    const keepFrom = points.findIndex((p) => p.t >= newest - WINDOW_S);
    if (keepFrom > 0) points.splice(0, keepFrom);
    else if (keepFrom === -1) points.length = 0;
  }
}

function drawPlot() {
  const canvas = byId("steering-plot");
  const ctx = canvas.getContext("2d");
  const { width, height } = canvas;
  const pad = { left: 46, right: 12, top: 10, bottom: 28 };
  ctx.clearRect(0, 0, width, height);
  ctx.font = "12px system-ui, sans-serif";
  const newest = newestTime();
  if (!Number.isFinite(newest)) {
    ctx.fillStyle = "#5b616b";
    ctx.fillText("no steering yet", pad.left + 10, height / 2);
    return;
  }
  prune(newest);
  const start = newest - WINDOW_S;
  const plotWidth = width - pad.left - pad.right;
  const plotHeight = height - pad.top - pad.bottom;
  const x = (t) => pad.left + ((t - start) / WINDOW_S) * plotWidth;
  const y = (v) => pad.top + (1 - (Math.max(-1, Math.min(1, v)) + 1) / 2) * plotHeight;

  ctx.lineWidth = 1;
  ctx.setLineDash([]);
  ctx.strokeStyle = "#e1e4e8";
  ctx.fillStyle = "#333";
  ctx.textAlign = "right";
  ctx.textBaseline = "middle";
  for (const v of [-1, -0.5, 0, 0.5, 1]) {
    ctx.strokeStyle = v === 0 ? "#9aa0aa" : "#e1e4e8";
    ctx.beginPath();
    ctx.moveTo(pad.left, y(v));
    ctx.lineTo(width - pad.right, y(v));
    ctx.stroke();
    ctx.fillText(v.toFixed(1), pad.left - 6, y(v));
  }
  ctx.textAlign = "center";
  ctx.textBaseline = "top";
  for (let ago = 0; ago <= WINDOW_S; ago += 5) {
    const at = x(newest - ago);
    ctx.strokeStyle = "#e1e4e8";
    ctx.beginPath();
    ctx.moveTo(at, pad.top);
    ctx.lineTo(at, pad.top + plotHeight);
    ctx.stroke();
    ctx.fillText(ago === 0 ? "now" : `\u2212${ago} s`, at, pad.top + plotHeight + 6);
  }

  ctx.lineWidth = 2;
  for (const [name, points] of Object.entries(series)) {
    if (!points.length) continue;
    ctx.strokeStyle = LINES[name].color;
    ctx.setLineDash(LINES[name].dash);
    ctx.beginPath();
    points.forEach((p, i) => (i ? ctx.lineTo(x(p.t), y(p.v)) : ctx.moveTo(x(p.t), y(p.v))));
    ctx.stroke();
  }
  ctx.setLineDash([]);
}

function showImage(id, dataUrl) {
  const img = byId(id);
  const placeholder = document.querySelector(`.placeholder[data-for="${id}"]`);
  if (!dataUrl) {
    img.hidden = true;
    placeholder.hidden = false;
    return;
  }
  if (img.getAttribute("src") !== dataUrl) img.src = dataUrl;
  img.hidden = false;
  placeholder.hidden = true;
}

function setMetric(name, text) {
  document.querySelector(`#live-metrics [data-metric="${name}"]`).textContent = text;
}

function metres(value) {
  if (typeof value !== "number") return "–";
  return Math.abs(value) >= 1000 ? `${(value / 1000).toFixed(2)} km` : `${value.toFixed(1)} m`;
}

function showMetrics(event) {
  const state = event.state;
  setMetric("in_lane_pct", typeof event.in_lane_pct === "number" ? `${event.in_lane_pct.toFixed(1)} %` : "–");
  setMetric("lateral_deviation_m", state ? `${state.lateral_deviation_m.toFixed(2)} m` : "–");
  setMetric("lane_departures", state ? String(state.lane_departures) : "–");
  setMetric("offroad_events", state ? String(state.offroad_events) : "–");
  setMetric("distance_m", state ? metres(state.distance_m) : "–");
  setMetric("expert_takeovers", state ? String(state.expert_takeovers) : "–");
  setMetric("driver", state ? `${state.driver}${state.in_lane ? "" : " (out of lane)"}` : "–");
  const speed = state?.speed_mps ?? event.frame?.speed_mps;
  setMetric("speed_mps", typeof speed === "number" ? `${speed.toFixed(1)} m/s` : "–");
}

function showSummary(event) {
  const frame = event.frame;
  const words = [`simulator ${event.sim}`];
  if (frame) {
    words.push(frame.town, `weather ${frame.weather}`, `frame ${frame.seq}`, `sim time ${frame.sim_time_s.toFixed(1)} s`);
  } else {
    words.push("no camera frame yet");
  }
  words.push(`tick ${event.tick}`);
  byId("live-summary").textContent = words.join(" \u00b7 ");
}

function showBus(event) {
  const bus = byId("live-bus");
  bus.textContent = event.bus;
  bus.dataset.state = event.bus === "connected" ? "ok" : "waiting";
  const list = byId("live-services");
  const key = JSON.stringify(event.services);
  if (list.dataset.key !== key) {
    list.dataset.key = key;
    list.replaceChildren(
      ...(event.services.length
        ? event.services.map((s) => el("li", { text: `${s.service} (${s.instance})` }))
        : [el("li", { text: "none on the bus" })]),
    );
  }
}

function showRemapping(event) {
  const latent = event.latent;
  activeRemapping = latent ? latent.remapping : null;
  byId("live-remapping").textContent = activeRemapping ?? "unknown (no latent yet)";
  byId("live-model").textContent = latent
    ? `perception ${latent.model}, ${latent.num_classes} classes${event.steering ? `; control ${event.steering.model}` : ""}`
    : "";
  byId("live-reconstruction-set").textContent = activeRemapping ? `label set ${activeRemapping}` : "its label set";
  const select = byId("pipeline-remapping");
  if (!remappingChosen && activeRemapping && select.value !== activeRemapping) {
    if ([...select.options].some((o) => o.value === activeRemapping)) select.value = activeRemapping;
  }
}

function onEvent(message) {
  let event;
  try {
    event = JSON.parse(message.data);
  } catch (err) {
    console.error("a live event that is not JSON", err);
    return;
  }
  lastEventAt = performance.now();
  lastEvent = event;
  showStreamStatus();
  for (const job of [...(event.jobs || [])].reverse()) shared.liveJobs.set(job.job, { ...job, id: job.job });
  emit("jobs", shared.liveJobs);

  showSummary(event);
  showImage("live-camera", event.camera);
  showImage("live-semantic", event.semantic);
  showImage("live-reconstruction", event.reconstruction);
  renderLegend(byId("live-semantic-legend"), event.semantic_labels || shared.labels);
  renderLegend(byId("live-reconstruction-legend"), event.reconstruction_labels || []);
  if (event.frame) addPoint("expert", event.frame.sim_time_s, event.frame.steer_expert, event.frame.seq);
  if (event.steering) addPoint("learned", event.steering.sim_time_s, event.steering.steer, event.steering.seq);
  if (event.state) addPoint("applied", event.state.sim_time_s, event.state.steer_applied, event.state.seq);
  drawPlot();
  const steer = [
    event.frame ? `expert ${event.frame.steer_expert.toFixed(3)}` : null,
    event.steering ? `learned ${event.steering.steer.toFixed(3)}` : null,
    event.state ? `applied ${event.state.steer_applied.toFixed(3)}` : null,
  ].filter(Boolean);
  byId("steering-now").textContent = steer.length ? `now: ${steer.join(", ")}` : "";
  showMetrics(event);
  showBus(event);
  showRemapping(event);
}

let source = null;
let retryTimer = null;

function showStreamStatus() {
  const status = byId("stream-status");
  let state;
  let text;
  if (source && source.readyState === EventSource.OPEN) {
    const quiet = lastEventAt ? (performance.now() - lastEventAt) / 1000 : Infinity;
    state = quiet > QUIET_S ? "connecting" : "open";
    text = quiet > QUIET_S
      ? `Live stream: connected, but no event for ${Number.isFinite(quiet) ? Math.round(quiet) + " s" : "a while"}`
      : `Live stream: connected \u00b7 bus: ${lastEvent ? lastEvent.bus : "unknown"}`;
  } else if (source && source.readyState === EventSource.CONNECTING) {
    state = "connecting";
    text = "Live stream: not connected (connecting\u2026)";
  } else {
    state = "closed";
    text = `Live stream: not connected (trying again every ${RETRY_S} s)`;
  }
  status.dataset.state = state;
  if (status.textContent !== text) status.textContent = text;
  byId("panel-live").dataset.stream = state;
  if (state !== "open" && lastEvent) {
    byId("live-summary").textContent = `Not connected to the live stream: what follows is the last event seen (tick ${lastEvent.tick}).`;
  }
}

function connect() {
  retryTimer = null;
  source = new EventSource("/live");
  source.addEventListener("open", showStreamStatus);
  source.addEventListener("live", onEvent);
  source.addEventListener("error", () => {
    showStreamStatus();
    // the browser retries a dropped stream itself; one it refused (not an event stream) it
    // closes, and then the page tries again
    if (source.readyState === EventSource.CLOSED && retryTimer === null) {
      retryTimer = setTimeout(connect, RETRY_S * 1000);
    }
  });
  showStreamStatus();
}

function fillSwitch(tables) {
  const select = byId("pipeline-remapping");
  const chosen = select.value || activeRemapping;
  select.replaceChildren(
    ...tables.map((t) => el("option", { value: t.name, text: `${t.name} (${t.targets.length} labels${t.builtin ? ", built-in" : ""})` })),
  );
  if (chosen && tables.some((t) => t.name === chosen)) select.value = chosen;
}

async function switchRemapping(event) {
  event.preventDefault();
  const box = byId("pipeline-message");
  const button = byId("pipeline-switch");
  const name = byId("pipeline-remapping").value;
  clear(box);
  if (!name) {
    show(box, "error", "Choose a remapping table first.");
    return;
  }
  button.disabled = true;
  show(box, "info", `Asking perception and control to switch to ${name}\u2026`);
  try {
    const reply = await put("/pipeline/remapping", { name });
    const lines = reply.services.map((s) => el("li", { text: `${s.service}: ${s.ok ? "accepted" : "refused"}${s.model ? ` \u2014 model ${s.model}` : ""}` }));
    show(box, "ok", [el("strong", { text: `The pipeline now runs ${reply.remapping}.` }), el("ul", {}, lines)]);
  } catch (err) {
    showError(box, err);
  } finally {
    button.disabled = false;
  }
}

export function initLive() {
  renderLegend(byId("live-semantic-legend"), shared.labels);
  on("labels", (labels) => {
    if (!lastEvent) renderLegend(byId("live-semantic-legend"), labels);
  });
  on("remappings", fillSwitch);
  byId("pipeline-remapping").addEventListener("change", () => (remappingChosen = true));
  byId("pipeline-form").addEventListener("submit", switchRemapping);
  drawPlot();
  connect();
  setInterval(showStreamStatus, 1000);
}
