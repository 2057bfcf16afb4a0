// The dashboard's entry point: the tabs, the API token field, what every panel reads at
// start (labels, presets, tables, datasets), then each panel.

import { get, setToken, showError, token } from "./api.js";
import { byId } from "./dom.js";
import { emit, shared } from "./shared.js";
import { initComparisons } from "./comparisons.js";
import { initDatasets, loadDatasets } from "./datasets.js";
import { initLive } from "./live.js";
import { initRemappings, loadRemappings } from "./remappings.js";
import { initStudies } from "./studies.js";

const PANELS = ["live", "studies", "comparisons", "remappings", "datasets"];

function select(panel, { focus = false, remember = true } = {}) {
  if (!PANELS.includes(panel)) panel = "live";
  for (const name of PANELS) {
    const tab = byId(`tab-${name}`);
    const chosen = name === panel;
    tab.setAttribute("aria-selected", String(chosen));
    byId(`panel-${name}`).hidden = !chosen;
  }
  if (focus) byId(`tab-${panel}`).focus();
  if (remember && location.hash !== `#${panel}`) history.replaceState(null, "", `#${panel}`);
}

function initTabs() {
  const tabs = PANELS.map((name) => byId(`tab-${name}`));
  tabs.forEach((tab, i) => {
    tab.addEventListener("click", () => select(PANELS[i]));
    // arrow keys, Home and End move between tabs as well as Tab does
    tab.addEventListener("keydown", (event) => {
      const moves = { ArrowRight: i + 1, ArrowLeft: i - 1, Home: 0, End: tabs.length - 1 };
      if (!(event.key in moves)) return;
      event.preventDefault();
      select(PANELS[(moves[event.key] + tabs.length) % tabs.length], { focus: true });
    });
  });
  window.addEventListener("hashchange", () => select(location.hash.slice(1), { remember: false }));
  select(location.hash.slice(1) || "live", { remember: false });
}

function initToken() {
  const input = byId("api-token");
  input.value = token();
  input.addEventListener("input", () => setToken(input.value.trim()));
  byId("token-form").addEventListener("submit", (event) => event.preventDefault());
  byId("api-token-forget").addEventListener("click", () => {
    input.value = "";
    setToken("");
    input.focus();
  });
}

async function loadLabels() {
  try {
    shared.labels = await get("/labels");
  } catch (err) {
    showError(byId("tables-message"), err);
  }
  emit("labels", shared.labels);
}

// The presets from the API's OpenAPI schema: the page offers what this service accepts.
async function loadSchema() {
  try {
    const schema = await get("/openapi.json");
    const preset = schema.components.schemas.StudyRequest.properties.preset;
    shared.presets = preset.enum;
    shared.defaultPreset = preset.default ?? preset.enum[0];
  } catch (err) {
    for (const id of ["study-form-message", "comparison-form-message"]) showError(byId(id), err);
  }
  emit("presets", shared.presets);
}

initTabs();
initToken();
initLive();
initStudies();
initComparisons();
initRemappings();
initDatasets();
loadLabels();
loadSchema();
loadRemappings();
loadDatasets();
