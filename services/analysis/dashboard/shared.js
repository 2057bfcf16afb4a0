// What several panels read: the labels, the remapping tables, the datasets and the presets,
// with a change notice per topic.

export const shared = {
  labels: [], // the 13 CARLA labels: [{id, name, color}]
  remappings: [], // GET /remappings
  datasets: [], // GET /datasets
  presets: [], // the preset names the API accepts (its OpenAPI schema)
  defaultPreset: "smoke",
  liveJobs: new Map(), // job id -> newest slr.JobEvent/1 from the live stream
};

const listeners = new Map();

export function on(topic, listener) {
  if (!listeners.has(topic)) listeners.set(topic, []);
  listeners.get(topic).push(listener);
}

export function emit(topic, value) {
  for (const listener of listeners.get(topic) || []) {
    try {
      listener(value);
    } catch (err) {
      console.error(`a ${topic} listener failed`, err);
    }
  }
}

export function labelColor(name) {
  const label = shared.labels.find((x) => x.name === name);
  return label ? label.color : [128, 128, 128];
}
