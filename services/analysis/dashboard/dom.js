// Small helpers the panels share: building elements, numbers in words, label swatches.

export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (key === "class") node.className = value;
    else if (key === "text") node.textContent = value;
    else if (key === "dataset") Object.assign(node.dataset, value);
    else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value === true ? "" : value);
  }
  for (const child of children.flat()) {
    if (child === undefined || child === null) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

export const byId = (id) => document.getElementById(id);

export function rgb(color) {
  return `rgb(${color[0]}, ${color[1]}, ${color[2]})`;
}

export function swatch(color) {
  return el("span", { class: "swatch", style: `background: ${rgb(color)}`, "aria-hidden": "true" });
}

// A legend that names each label beside its swatch; redrawn only when the set changes.
export function renderLegend(list, labels) {
  const key = JSON.stringify(labels);
  if (list.dataset.key === key) return;
  list.dataset.key = key;
  list.replaceChildren(
    ...labels.map((label) => el("li", { dataset: { label: label.name } }, swatch(label.color), label.name)),
  );
}

// A number for people: `digits` significant digits, scientific when very small or large.
export function num(value, digits = 3) {
  if (value === null || value === undefined) return "–";
  if (typeof value !== "number") return String(value);
  if (!Number.isFinite(value)) return String(value);
  const size = Math.abs(value);
  if (size !== 0 && (size < 1e-3 || size >= 1e5)) return value.toExponential(digits - 1);
  return Number(value.toPrecision(digits)).toString();
}

export function pct(fraction, digits = 1) {
  return fraction === null || fraction === undefined ? "–" : `${(fraction * 100).toFixed(digits)} %`;
}

export function interval(ci, digits = 3) {
  return Array.isArray(ci) ? `[${num(ci[0], digits)}, ${num(ci[1], digits)}]` : "–";
}

export function shortId(id) {
  return id.slice(0, 8);
}

export function integerOrRaw(text) {
  // what the user typed, as a number when it is one: the service's 422 names anything else
  const trimmed = text.trim();
  if (trimmed === "") return undefined;
  const value = Number(trimmed);
  return Number.isFinite(value) ? value : trimmed;
}

// Replace `container`'s children, giving keyboard focus back to the control that had it
// (matched by its data-action and data-id) when the new children have one like it.
export function replaceKeepingFocus(container, children) {
  const focused = document.activeElement;
  const hadFocus = focused && container.contains(focused) ? focused.dataset : null;
  container.replaceChildren(...children);
  if (hadFocus && hadFocus.action) {
    const again = container.querySelector(`[data-action="${hadFocus.action}"][data-id="${hadFocus.id}"]`);
    if (again) again.focus();
  }
}
