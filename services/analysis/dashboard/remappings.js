// The Remappings panel: every table, and an editor with one select per CARLA label that
// saves only the labels chosen, so that the service's 422 names the label still missing.

import { clear, del, get, put, show, showError } from "./api.js";
import { byId, el, replaceKeepingFocus, swatch } from "./dom.js";
import { emit, on, shared } from "./shared.js";

export async function loadRemappings() {
  const box = byId("tables-message");
  try {
    shared.remappings = await get("/remappings");
    clear(box, "list");
  } catch (err) {
    showError(box, err, "list");
  }
  emit("remappings", shared.remappings);
}

function renderTables(tables) {
  const rows = tables.map((table) =>
    el(
      "tr",
      { dataset: { table: table.name } },
      el("th", { scope: "row", text: table.name }),
      el("td", { text: table.builtin ? "built-in" : "user" }),
      el("td", {}, el("ul", { class: "legend target-swatches", "aria-label": `target labels of ${table.name}` }, table.targets.map((t) => el("li", {}, swatch(t.color), t.name)))),
      el(
        "td",
        {},
        el(
          "div",
          { class: "actions" },
          el("button", { type: "button", dataset: { action: "edit", id: table.name }, "aria-label": `Edit a copy of ${table.name}`, text: "Edit", onclick: () => edit(table.name) }),
          table.builtin
            ? null
            : el("button", { type: "button", dataset: { action: "delete", id: table.name }, "aria-label": `Delete ${table.name}`, text: "Delete", onclick: () => remove(table.name) }),
        ),
      ),
    ),
  );
  replaceKeepingFocus(byId("tables-table").tBodies[0], rows);

  const start = byId("editor-start");
  const chosen = start.value;
  start.replaceChildren(el("option", { value: "", text: "blank" }), ...tables.map((t) => el("option", { value: t.name, text: t.name })));
  if (tables.some((t) => t.name === chosen)) start.value = chosen;
}

function selects() {
  return [...byId("editor-labels").querySelectorAll("select")];
}

function buildEditor(labels) {
  const rows = labels.map((label) => {
    const id = `map-${label.name}`;
    return el(
      "div",
      { class: "editor-row" },
      el("label", { for: id }, swatch(label.color), label.name),
      el(
        "select",
        { id, name: label.name, dataset: { label: label.name }, onchange: (e) => e.target.removeAttribute("aria-invalid") },
        el("option", { value: "", text: "choose\u2026" }),
        labels.map((target) => el("option", { value: target.name, text: target.name })),
      ),
    );
  });
  byId("editor-labels").replaceChildren(...rows);
}

function fill(table) {
  for (const select of selects()) select.value = table ? table.mapping[select.dataset.label] ?? "" : "";
}

function edit(name) {
  const table = shared.remappings.find((t) => t.name === name);
  byId("editor-start").value = name;
  fill(table);
  byId("editor-name").value = table && !table.builtin ? table.name : "";
  clear(byId("editor-message"));
  byId("editor-name").focus();
}

function loadIntoEditor() {
  const name = byId("editor-start").value;
  if (!name) {
    fill(null);
    byId("editor-name").value = "";
  } else {
    edit(name);
  }
}

async function remove(name) {
  const box = byId("tables-message");
  try {
    await del(`/remappings/${encodeURIComponent(name)}`);
    show(box, "ok", `Deleted table ${name}.`);
  } catch (err) {
    showError(box, err);
  }
  await loadRemappings();
}

function showPreview(name, saved) {
  const img = byId("editor-preview");
  const caption = byId("editor-preview-caption");
  const box = byId("editor-message");
  img.hidden = true;
  caption.hidden = true;
  img.onload = () => {
    img.hidden = false;
    caption.hidden = false;
    caption.textContent = `Fig. 5 for ${name}: RGB, the 13-label map and the map remapped by ${name}`;
    show(box, "ok", `${saved} Its Fig. 5 preview is below.`);
  };
  img.onerror = () => show(box, "error", `The Fig. 5 preview of ${name} did not load (GET /remappings/${name}/figure.png).`);
  // the table may have changed under the same name: never the browser's cached picture
  img.src = `/remappings/${encodeURIComponent(name)}/figure.png?saved=${Date.now()}`;
}

async function save(event) {
  event.preventDefault();
  const box = byId("editor-message");
  const nameInput = byId("editor-name");
  const button = byId("editor-save");
  clear(box);
  nameInput.removeAttribute("aria-invalid");
  for (const select of selects()) select.removeAttribute("aria-invalid");
  const name = nameInput.value.trim();
  if (!name) {
    nameInput.setAttribute("aria-invalid", "true");
    show(box, "error", "Give the table a name.");
    nameInput.focus();
    return;
  }
  const mapping = {};
  for (const select of selects()) if (select.value) mapping[select.dataset.label] = select.value;
  button.disabled = true;
  try {
    const table = await put(`/remappings/${encodeURIComponent(name)}`, { mapping });
    const saved = `Saved ${table.name}: ${table.targets.length} target labels (${table.targets.map((t) => t.name).join(", ")}).`;
    show(box, "ok", `${saved} Rendering its Fig. 5 preview\u2026`);
    showPreview(table.name, saved);
    await loadRemappings();
  } catch (err) {
    showError(box, err);
    const label = err.detail && typeof err.detail === "object" && !Array.isArray(err.detail) ? err.detail.label : null;
    const select = label ? byId(`map-${label}`) : null;
    if (select) {
      select.setAttribute("aria-invalid", "true");
      select.focus();
    } else if (Array.isArray(err.detail) && err.detail.some((issue) => (issue.loc || []).includes("name"))) {
      nameInput.setAttribute("aria-invalid", "true");
    }
  } finally {
    button.disabled = false;
  }
}

export function initRemappings() {
  on("remappings", renderTables);
  on("labels", buildEditor);
  byId("editor-load").addEventListener("click", loadIntoEditor);
  byId("editor-form").addEventListener("submit", save);
}
