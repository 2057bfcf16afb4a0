// Ranked bars of a study's labels as SVG: one bar per label in rank order, its 95% interval
// as a whisker, labels that are not important hatched (a cue besides colour), each bar named
// on the axis and in its tooltip.

import { num, rgb } from "./dom.js";
import { labelColor } from "./shared.js";

const SVG = "http://www.w3.org/2000/svg";

function svg(tag, attrs = {}, text) {
  const node = document.createElementNS(SVG, tag);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, String(value));
  if (text !== undefined) node.textContent = text;
  return node;
}

// About `count` round values (1, 2 or 5 times a power of ten apart) from lo to hi
function ticks(lo, hi, count = 5) {
  const rough = (hi - lo) / count;
  const power = 10 ** Math.floor(Math.log10(rough));
  const step = [1, 2, 5, 10].map((m) => m * power).find((s) => s >= rough);
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) {
    out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  }
  return out;
}

// rows: [{label, <value>, <value>_ci, important, rank}], best first
export function rankedBars(rows, value, title, axisTitle) {
  const width = 760;
  const height = 330;
  const pad = { left: 70, right: 16, top: 30, bottom: 96 };
  const values = rows.map((r) => r[value]);
  const cis = rows.map((r) => r[`${value}_ci`]).filter(Array.isArray);
  let lo = Math.min(0, ...values, ...cis.map((c) => c[0]));
  let hi = Math.max(0, ...values, ...cis.map((c) => c[1]));
  if (hi === lo) hi = lo + 1;
  const margin = (hi - lo) * 0.05;
  lo -= lo < 0 ? margin : 0;
  hi += margin;
  const plotWidth = width - pad.left - pad.right;
  const plotHeight = height - pad.top - pad.bottom;
  const y = (v) => pad.top + ((hi - v) / (hi - lo)) * plotHeight;
  const band = plotWidth / rows.length;
  const barWidth = band * 0.62;

  const root = svg("svg", {
    viewBox: `0 0 ${width} ${height}`,
    role: "img",
    "aria-labelledby": "bars-title",
    class: "ranked-bars",
  });
  root.append(svg("title", { id: "bars-title" }, title));
  const defs = svg("defs");
  const hatch = svg("pattern", { id: "bars-hatch", patternUnits: "userSpaceOnUse", width: 7, height: 7, patternTransform: "rotate(45)" });
  hatch.append(svg("line", { x1: 0, y1: 0, x2: 0, y2: 7, stroke: "#fff", "stroke-width": 3 }));
  defs.append(hatch);
  root.append(defs);
  root.append(svg("text", { x: pad.left, y: 18, "font-weight": "600" }, title));

  for (const tick of ticks(lo, hi)) {
    root.append(svg("line", { class: "grid", x1: pad.left, x2: width - pad.right, y1: y(tick), y2: y(tick) }));
    root.append(svg("text", { x: pad.left - 6, y: y(tick) + 4, "text-anchor": "end" }, num(tick, 2)));
  }
  const middle = pad.top + plotHeight / 2;
  root.append(svg("text", { x: 14, y: middle, "text-anchor": "middle", transform: `rotate(-90 14 ${middle})` }, axisTitle));
  root.append(svg("line", { class: "axis", x1: pad.left, x2: width - pad.right, y1: y(0), y2: y(0) }));
  root.append(svg("line", { class: "axis", x1: pad.left, x2: pad.left, y1: pad.top, y2: pad.top + plotHeight }));

  rows.forEach((row, i) => {
    const centre = pad.left + band * (i + 0.5);
    const top = y(Math.max(0, row[value]));
    const bottom = y(Math.min(0, row[value]));
    const ci = row[`${value}_ci`];
    const group = svg("g", { class: "bar", "data-label": row.label, "data-important": String(row.important) });
    group.append(
      svg("title", {}, `${row.label}: ${num(row[value])}${Array.isArray(ci) ? `, 95% interval [${num(ci[0])}, ${num(ci[1])}]` : ""}${row.important ? ", important" : ", not important"}`),
    );
    const rect = { x: centre - barWidth / 2, y: top, width: barWidth, height: Math.max(1, bottom - top) };
    group.append(svg("rect", { ...rect, fill: rgb(labelColor(row.label)), stroke: "#111", "stroke-width": 0.8 }));
    if (!row.important) group.append(svg("rect", { ...rect, fill: "url(#bars-hatch)", opacity: 0.75 }));
    if (Array.isArray(ci)) {
      const cap = barWidth * 0.25;
      group.append(svg("line", { class: "whisker", x1: centre, x2: centre, y1: y(ci[0]), y2: y(ci[1]) }));
      for (const end of ci) {
        group.append(svg("line", { class: "whisker", x1: centre - cap, x2: centre + cap, y1: y(end), y2: y(end) }));
      }
    }
    const labelY = pad.top + plotHeight + 12;
    group.append(svg("text", { x: centre, y: labelY, "text-anchor": "end", transform: `rotate(-40 ${centre} ${labelY})` }, row.label));
    root.append(group);
  });
  return root;
}
