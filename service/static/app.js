// The asa-geoloc page: posts a picked or dropped image to /localize or /navigate and shows the ranked
// results with thumbnails, scores, coordinates, and their footprints on an overview of the gallery.
"use strict";

const PANELS = {
  localize: { endpoint: "/localize", images: "/tiles/", view: "satellite" },
  navigate: { endpoint: "/navigate", images: "/flight-images/", view: "drone" },
};
let overview = {};

// With API keys configured on the server, the key typed into the page is kept for this tab only.
const apiKey = () => sessionStorage.getItem("asa-api-key") || "";
const authHeaders = () => (apiKey() ? { "X-API-Key": apiKey() } : {});

async function loadThumbnail(img, url) {
  if (!apiKey()) { img.src = url; return; }
  const response = await fetch(url, { headers: authHeaders() });
  if (response.ok) img.src = URL.createObjectURL(await response.blob());
}

function askForKey() {
  const form = document.getElementById("key-form");
  form.hidden = false;
  form.onsubmit = (e) => {
    e.preventDefault();
    sessionStorage.setItem("asa-api-key", document.getElementById("key-input").value.trim());
    form.hidden = true;
    start();
  };
}

function el(tag, attrs = {}, text = "") {
  const node = document.createElementNS(tag === "svg" || attrs.svg ? "http://www.w3.org/2000/svg" : "http://www.w3.org/1999/xhtml", tag);
  for (const [k, v] of Object.entries(attrs)) if (k !== "svg") node.setAttribute(k, v);
  if (text) node.textContent = text;
  return node;
}

function projector(bbox, width = 400, height = 300, pad = 12) {
  const [w, s, e, n] = bbox;
  const sx = (width - 2 * pad) / Math.max(e - w, 1e-9), sy = (height - 2 * pad) / Math.max(n - s, 1e-9);
  const scale = Math.min(sx, sy);
  return ([lon, lat]) => [pad + (lon - w) * scale, height - pad - (lat - s) * scale];
}

function drawMap(name, features) {
  const svg = document.getElementById(`${name}-map`);
  svg.replaceChildren();
  const extent = overview[PANELS[name].view];
  if (!extent || !extent.bbox) return;
  const project = projector(extent.bbox);
  const [w, s, e, n] = extent.bbox;
  const corners = [[w, s], [e, s], [e, n], [w, n]].map(project);
  svg.append(el("polygon", { svg: true, class: "extent", points: corners.map((p) => p.join(",")).join(" ") }));
  [...features].reverse().forEach((f) => {
    const best = f.properties.rank === 1 ? " best" : "";
    if (f.geometry && f.geometry.type === "Polygon") {
      const points = f.geometry.coordinates[0].map(project).map((p) => p.join(",")).join(" ");
      svg.append(el("polygon", { svg: true, class: "hit" + best, points }));
    } else if (f.geometry && f.geometry.type === "Point") {
      const [x, y] = project(f.geometry.coordinates);
      svg.append(el("circle", { svg: true, class: "hit" + best, cx: x, cy: y, r: best ? 6 : 4 }));
    }
  });
}

function showResults(name, collection) {
  const list = document.getElementById(`${name}-results`);
  list.replaceChildren();
  for (const f of collection.features) {
    const p = f.properties;
    const item = el("li", { "data-rank": p.rank });
    item.append(el("span", { class: "rank" }, `#${p.rank}`));
    const img = el("img", { alt: p.name });
    loadThumbnail(img, `${PANELS[name].images}${p.id}?size=192`);
    item.append(img);
    const text = el("div");
    text.append(el("div", { class: "name" }, p.name));
    text.append(el("div", {}, `score ${p.score.toFixed(3)}`));
    const where = p.center ? `${p.center[1].toFixed(6)}, ${p.center[0].toFixed(6)}` : "position unknown";
    text.append(el("div", { class: "coords" }, where));
    if (p.timestamp) text.append(el("div", { class: "muted" }, `${p.flight || ""} ${p.timestamp}`));
    item.append(text);
    list.append(item);
  }
  drawMap(name, collection.features);
}

async function submit(name, file) {
  const message = document.getElementById(`${name}-message`);
  message.className = "message";
  message.textContent = `sending ${file.name}…`;
  const body = new FormData();
  body.append("image", file);
  try {
    const response = await fetch(`${PANELS[name].endpoint}?top_k=5`, { method: "POST", body, headers: authHeaders() });
    const data = await response.json();
    if (response.status === 401 || response.status === 403) askForKey();
    if (!response.ok) {
      message.className = "message error";
      message.textContent = `${data.title || response.status}: ${data.detail || ""} (request ${data.request_id || "?"})`;
      return;
    }
    const t = data.timing_ms;
    message.textContent = `${data.features.length} results in ${t.total.toFixed(0)} ms (inference ${t.inference.toFixed(0)} ms)`;
    showResults(name, data);
  } catch (error) {
    message.className = "message error";
    message.textContent = `request failed: ${error}`;
  }
}

function wire(name) {
  const drop = document.getElementById(`${name}-drop`);
  const input = document.getElementById(`${name}-file`);
  input.addEventListener("change", () => input.files[0] && submit(name, input.files[0]));
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    if (e.dataTransfer.files[0]) submit(name, e.dataTransfer.files[0]);
  });
}

async function start() {
  const status = document.getElementById("status");
  try {
    const response = await fetch("/readyz");
    const ready = await response.json();
    if (!response.ok) throw new Error(ready.detail || response.status);
    const extent = await fetch("/overview", { headers: authHeaders() });
    if (extent.status === 401 || extent.status === 403) askForKey();
    overview = extent.ok ? await extent.json() : {};
    status.textContent = `ready: ${ready.satellite_vectors} satellite tiles` +
      (ready.drone_vectors ? `, ${ready.drone_vectors} flight photos` : ", no flight records loaded");
    if (!ready.drone_vectors) document.getElementById("navigate-panel").classList.add("muted");
    drawMap("localize", []);
    drawMap("navigate", []);
  } catch (error) {
    status.textContent = `server not ready: ${error}`;
  }
}

wire("localize");
wire("navigate");
start();
