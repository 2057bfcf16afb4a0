// The REST client of the page: JSON in and out, the bearer token on every request that
// changes state, and errors that carry the service's own words.

const TOKEN_KEY = "slr.apiToken";
const STATE_CHANGING = new Set(["POST", "PUT", "PATCH", "DELETE"]);

export function token() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

export function setToken(value) {
  if (value) sessionStorage.setItem(TOKEN_KEY, value);
  else sessionStorage.removeItem(TOKEN_KEY);
}

export class ApiError extends Error {
  constructor(method, path, status, detail) {
    super(`${method} ${path}: ${status}`);
    this.method = method;
    this.path = path;
    this.status = status;
    this.detail = detail;
  }
}

export async function request(method, path, body) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const bearer = token();
  if (bearer && STATE_CHANGING.has(method)) headers.Authorization = `Bearer ${bearer}`;
  let response;
  try {
    response = await fetch(path, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
      cache: "no-store",
    });
  } catch (err) {
    throw new ApiError(method, path, 0, `the service did not answer (${err.message})`);
  }
  if (response.status === 204) return null;
  const text = await response.text();
  let data = null;
  if (text) {
    try {
      data = JSON.parse(text);
    } catch {
      data = text;
    }
  }
  if (!response.ok) {
    const detail = data && typeof data === "object" && "detail" in data ? data.detail : data;
    throw new ApiError(method, path, response.status, detail ?? response.statusText);
  }
  return data;
}

export const get = (path) => request("GET", path);
export const post = (path, body) => request("POST", path, body ?? {});
export const put = (path, body) => request("PUT", path, body);
export const del = (path) => request("DELETE", path);

function issueText(issue) {
  const where = (issue.loc || []).filter((part) => part !== "body").join(".");
  return where ? `${where}: ${issue.msg}` : issue.msg;
}

function element(tag, text, className) {
  const node = document.createElement(tag);
  if (text !== undefined) node.textContent = text;
  if (className) node.className = className;
  return node;
}

// The nodes that say what went wrong: the status, the service's message, and each detail
// the service gave (validation issues, per-service replies of a refused remapping).
export function errorNodes(err) {
  const nodes = [];
  if (!(err instanceof ApiError)) {
    nodes.push(element("strong", `Error: ${err.message || err}`));
    return nodes;
  }
  const detail = err.detail;
  const head =
    err.status === 0
      ? `${err.method} ${err.path}: no answer`
      : `${err.method} ${err.path} answered ${err.status}`;
  if (err.status === 401) {
    nodes.push(element("strong", "This needs the API token: enter it in the \u201cAPI token\u201d field at the top."));
  }
  nodes.push(element("strong", head));
  if (Array.isArray(detail)) {
    const list = element("ul");
    for (const issue of detail) {
      list.append(element("li", typeof issue === "object" ? issueText(issue) : String(issue)));
    }
    nodes.push(list);
  } else if (detail && typeof detail === "object") {
    nodes.push(element("span", detail.message ?? JSON.stringify(detail)));
    if (Array.isArray(detail.services)) {
      const list = element("ul", undefined, "replies");
      for (const reply of detail.services) {
        const verdict = reply.ok ? "accepted" : "refused";
        const words = [`${reply.service}: ${verdict}`];
        if (reply.model) words.push(`model ${reply.model}`);
        if (reply.message) words.push(reply.message);
        list.append(element("li", words.join(" \u2014 ")));
      }
      nodes.push(list);
    }
  } else if (detail) {
    nodes.push(element("span", String(detail)));
  }
  return nodes;
}

// Show a message in one of the page's message boxes: kind "error", "ok" or "info". `origin`
// names what put it there when that is a periodic read ("list"), which then clears only its
// own message, never the word on an action the user took.
export function show(box, kind, content, origin) {
  box.hidden = false;
  box.dataset.kind = kind;
  if (origin) box.dataset.origin = origin;
  else delete box.dataset.origin;
  box.replaceChildren(...(typeof content === "string" ? [document.createTextNode(content)] : content));
}

export function showError(box, err, origin) {
  show(box, "error", errorNodes(err), origin);
  box.dataset.status = err instanceof ApiError ? String(err.status) : "";
}

// Empty the box; with `origin`, only when that is what put its message there.
export function clear(box, origin) {
  if (origin && box.dataset.origin !== origin) return;
  box.hidden = true;
  box.replaceChildren();
  for (const key of ["kind", "status", "origin"]) delete box.dataset[key];
}
