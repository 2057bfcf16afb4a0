// Jobs as the page shows them: the REST list, overlaid with the newer status and progress
// the live stream carries, and the cells every job table shares.

import { el, replaceKeepingFocus, shortId } from "./dom.js";
import { on, shared } from "./shared.js";

const ORDER = { queued: 0, running: 1, done: 2, failed: 2, cancelled: 2, interrupted: 2 };
export const ACTIVE = new Set(["queued", "running"]);

// `job` with the live stream's word on it when that word is newer: a later status, or the
// same status further along.
export function withLive(job) {
  const event = shared.liveJobs.get(job.id);
  if (!event) return job;
  const rest = ORDER[job.status] ?? 0;
  const live = ORDER[event.status] ?? 0;
  const newer = live > rest || (live === rest && ACTIVE.has(job.status) && event.progress >= job.progress);
  return newer ? { ...job, status: event.status, progress: event.progress, message: event.message ?? job.message } : job;
}

// The REST list merged with live events for jobs of `kinds` the list does not have yet.
export function mergeJobs(jobs, kinds) {
  const known = new Set(jobs.map((job) => job.id));
  const merged = jobs.map(withLive);
  for (const [id, event] of shared.liveJobs) {
    if (known.has(id) || !kinds.includes(event.kind)) continue;
    merged.unshift({ id, kind: event.kind, status: event.status, progress: event.progress, message: event.message || "", request: {}, result: null });
  }
  return merged;
}

export function statusCell(job) {
  return el(
    "td",
    {},
    el("span", { class: "status", dataset: { status: job.status }, text: job.status }),
    job.message ? el("span", { class: "status-message", text: job.message }) : null,
  );
}

export function progressCell(job, what) {
  const percent = Math.round((job.progress || 0) * 100);
  return el(
    "td",
    {},
    el("progress", { max: "100", value: String(percent), "aria-label": `${what} progress` }),
    ` ${percent} %`,
  );
}

// A job's id cell: the short id, the whole one on hover (or shown whole with `whole`).
export function idCell(job, whole = false) {
  return el("td", {}, el("code", { title: job.id, text: whole ? job.id : shortId(job.id) }));
}

// One job's row: the `cells` of its kind, its status and progress, then `after` (its actions);
// `selected` marks the job whose detail is open.
export function jobRow(job, what, cells, { selected = false, after = [] } = {}) {
  return el(
    "tr",
    { dataset: { job: job.id, status: job.status }, class: selected ? "selected" : undefined },
    ...cells,
    statusCell(job),
    progressCell(job, `${what} ${shortId(job.id)}`),
    ...after,
  );
}

// A job table's rows, or one row across every column that says there are none.
export function fillJobTable(table, rows, emptyText) {
  const columns = String(table.tHead.rows[0].cells.length);
  replaceKeepingFocus(
    table.tBodies[0],
    rows.length ? rows : [el("tr", { class: "empty" }, el("td", { colspan: columns, text: emptyText }))],
  );
}

// A key that changes when any job's status or progress does: a table is redrawn only then,
// so that keyboard focus on its buttons survives the periodic refresh.
export function jobsKey(jobs) {
  return JSON.stringify(jobs.map((j) => [j.id, j.status, j.progress, j.message]));
}

// Keeps a job table current from the live stream: when a job of `kinds` changes status, the
// list is read again (a finished job brings its result); progress alone only redraws it.
export function followJobs(kinds, reload, redraw) {
  let lastStatuses = "";
  on("jobs", () => {
    const statuses = JSON.stringify([...shared.liveJobs.values()].filter((j) => kinds.includes(j.kind)).map((j) => [j.id, j.status]));
    if (statuses !== lastStatuses) {
      lastStatuses = statuses;
      reload();
    } else {
      redraw();
    }
  });
}
