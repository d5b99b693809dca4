// The asa-geoloc page: posts a picked or dropped image to /localize or /navigate and shows the ranked
// results with thumbnails and scores, on a Leaflet map whose basemap is the gallery's own tiles (no request
// leaves the server), with the refined position, the search prior and the ASA heat-maps (/explain); and
// posts several frames of a flight to a live track (/tracks), drawing its trajectory as it grows.
"use strict";

const PANELS = {
  localize: { endpoint: "/localize", images: "/tiles/", view: "satellite" },
  navigate: { endpoint: "/navigate", images: "/flight-images/", view: "drone" },
  track: { view: "satellite" },
};
const BASEMAP_LIMIT = 150; // tile overlays fetched per view change
const RANK_COLOURS = ["#d93025", "#f29900", "#f2c200", "#a8c023", "#5f9ea0"];
let overview = {};
const maps = {};
const layers = { localize: null, navigate: null, prior: null, track: null };
const basemaps = { localize: new Map(), navigate: new Map(), track: new Map() }; // gallery id -> overlay
const basemap = basemaps.localize; // the localize map's (what the page test reads)
const tileUrls = new Map(); // gallery id -> its thumbnail's object URL, fetched once for every map

// With API keys configured on the server, the key typed into the page is kept for this tab only.
const apiKey = () => sessionStorage.getItem("asa-api-key") || "";
const authHeaders = () => (apiKey() ? { "X-API-Key": apiKey() } : {});

async function imageUrl(url) {
  // a URL an <img> or an overlay can load: the URL itself, or with a key a blob URL of the fetched image
  if (!apiKey()) return url;
  const response = await fetch(url, { headers: authHeaders() });
  return response.ok ? URL.createObjectURL(await response.blob()) : "";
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
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text) node.textContent = text;
  return node;
}

const latLngs = (ring) => ring.map(([lon, lat]) => [lat, lon]);
const boundsOf = (ring) => L.latLngBounds(latLngs(ring));

function makeMap(name) {
  const map = L.map(`${name}-map`, { zoomSnap: 0.25, attributionControl: true });
  map.attributionControl.setPrefix("Leaflet");
  L.control.scale({ imperial: false }).addTo(map);
  const coords = L.control({ position: "bottomright" });
  coords.onAdd = () => el("div", { class: "coords-control", hidden: "" }); // shown once the pointer moves
  coords.addTo(map);
  map.on("mousemove", (e) => {
    const box = coords.getContainer();
    box.hidden = false;
    box.textContent = `${e.latlng.lat.toFixed(6)}, ${e.latlng.lng.toFixed(6)}`;
  });
  map.on("mouseout", () => { coords.getContainer().hidden = true; });
  // a view without positions (no flight records, or none placed) opens on the satellite gallery
  const own = overview[PANELS[name].view];
  const extent = own && own.bbox ? own : overview.satellite;
  if (extent && extent.bbox) {
    const [w, s, e, n] = extent.bbox;
    map.fitBounds([[s, w], [n, e]]);
  } else {
    map.setView([0, 0], 2);
  }
  maps[name] = map;
  return map;
}

async function loadBasemap(name) {
  // the satellite tiles in view of one map, drawn at their footprints; those already drawn are kept
  const map = maps[name];
  const drawn = basemaps[name];
  const b = map.getBounds();
  const box = [b.getWest(), b.getSouth(), b.getEast(), b.getNorth()].map((v) => v.toFixed(6)).join(",");
  const response = await fetch(`/tiles?bbox=${box}&limit=${BASEMAP_LIMIT}`, { headers: authHeaders() });
  if (!response.ok) return;
  for (const f of (await response.json()).features) {
    if (drawn.has(f.id) || !f.geometry) continue;
    drawn.set(f.id, null);
    if (!tileUrls.has(f.id)) tileUrls.set(f.id, imageUrl(`/tiles/${f.id}?size=256`));
    const url = await tileUrls.get(f.id);
    const overlay = L.imageOverlay(url, boundsOf(f.geometry.coordinates[0]), { className: "basemap-tile" });
    overlay.addTo(map).bringToBack();
    drawn.set(f.id, overlay);
  }
}

function drawResults(name, collection) {
  const map = maps[name];
  if (layers[name]) layers[name].remove();
  const group = L.featureGroup();
  [...collection.features].reverse().forEach((f) => {
    const p = f.properties;
    const colour = RANK_COLOURS[Math.min(p.rank - 1, RANK_COLOURS.length - 1)];
    const label = `#${p.rank} ${p.name}: score ${p.score.toFixed(3)}`;
    if (f.geometry && f.geometry.type === "Polygon") {
      const weight = p.rank === 1 ? 3 : 1.5;
      L.polygon(latLngs(f.geometry.coordinates[0]), { color: colour, weight, fillOpacity: 0.08, className: `hit rank-${p.rank}` })
        .bindTooltip(label).addTo(group);
    } else if (f.geometry && f.geometry.type === "Point") {
      const [lon, lat] = f.geometry.coordinates;
      L.circleMarker([lat, lon], { radius: p.rank === 1 ? 8 : 5, color: colour, className: `hit rank-${p.rank}` })
        .bindTooltip(label).addTo(group);
    }
  });
  if (collection.query_footprint) {
    L.polygon(latLngs(collection.query_footprint.coordinates[0]), { color: "#7b1fa2", dashArray: "6 4", fill: false, className: "query-footprint" })
      .bindTooltip("the query tile").addTo(group);
  }
  if (collection.position) {
    const [lon, lat] = collection.position.ground.coordinates;
    const how = collection.position.verified
      ? `verified by ${collection.position.matcher} (${collection.position.inliers} inliers)` : "top-1 centre";
    if (collection.position.footprint) {  // the photo's outline through the verified homography
      L.polygon(latLngs(collection.position.footprint.coordinates[0]), { color: "#1a73e8", weight: 2, fillOpacity: 0.12, className: "verified-footprint" })
        .bindTooltip(`the photo on the ground (${collection.position.matcher})`).addTo(group);
    }
    L.circle([lat, lon], { radius: collection.position.radius_m, color: "#1a73e8", className: "refined-radius" }).addTo(group);
    L.circleMarker([lat, lon], { radius: 4, color: "#1a73e8", fillOpacity: 1, className: "refined" })
      .bindTooltip(`refined position, ${how}, ±${collection.position.radius_m.toFixed(0)} m`).addTo(group);
  }
  group.addTo(map);
  layers[name] = group;
  if (group.getLayers().length) map.fitBounds(group.getBounds(), { padding: [30, 30], maxZoom: 19 });
}

function showResults(name, collection) {
  const list = document.getElementById(`${name}-results`);
  list.replaceChildren();
  for (const f of collection.features) {
    const p = f.properties;
    const item = el("li", { "data-rank": p.rank });
    item.append(el("span", { class: "rank" }, `#${p.rank}`));
    const img = el("img", { alt: p.name });
    imageUrl(`${PANELS[name].images}${p.id}?size=192`).then((url) => { img.src = url; });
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
  drawResults(name, collection);
}

async function explainInto(img, blob) {
  const body = new FormData();
  body.append("image", blob);
  const response = await fetch("/explain?format=png", { method: "POST", body, headers: authHeaders() });
  if (response.ok) img.src = URL.createObjectURL(await response.blob());
  return response.ok;
}

async function showExplanations(file, best) {
  // heat-maps of the query and of the best match, side by side
  const panel = document.getElementById("localize-explain");
  const shown = await explainInto(document.getElementById("explain-query"), file);
  if (best) {
    const tile = await fetch(`/tiles/${best.properties.id}`, { headers: authHeaders() });
    if (tile.ok) await explainInto(document.getElementById("explain-best"), await tile.blob());
  }
  panel.hidden = !shown;
}

async function runTrack(files) {
  // a live track: open one, post the frames in name order, draw the fused trajectory as it grows
  const message = document.getElementById("track-message");
  const list = document.getElementById("track-results");
  list.replaceChildren();
  message.className = "message";
  const opened = await fetch("/tracks", { method: "POST", headers: authHeaders() });
  const track = await opened.json();
  if (!opened.ok) {
    message.className = "message error";
    message.textContent = `${track.title || opened.status}: ${track.detail || ""}`;
    return;
  }
  if (layers.track) layers.track.remove();
  const line = L.polyline([], { color: "#1a73e8", className: "track-line" });
  layers.track = L.featureGroup([line]).addTo(maps.track);
  const sorted = [...files].sort((a, b) => a.name.localeCompare(b.name));
  for (const [k, file] of sorted.entries()) {
    message.textContent = `frame ${k + 1} of ${sorted.length}: ${file.name}…`;
    const response = await fetch(`/tracks/${track.id}/frames`, { method: "POST", body: file, headers: authHeaders() });
    const fix = await response.json();
    if (!response.ok) {
      message.className = "message error";
      message.textContent = `${file.name}: ${fix.title || response.status}: ${fix.detail || ""}`;
      return;
    }
    const [lon, lat] = fix.geometry.coordinates, p = fix.properties;
    line.addLatLng([lat, lon]);
    L.circleMarker([lat, lon], { radius: 4, color: p.verified ? "#188038" : "#f29900", className: "track-fix" })
      .bindTooltip(`frame ${p.frame}: ±${p.radius_m.toFixed(0)} m${p.verified ? ", verified" : ""}`).addTo(layers.track);
    maps.track.fitBounds(layers.track.getBounds(), { padding: [30, 30], maxZoom: 18 });
    const item = el("li");
    item.append(el("span", { class: "rank" }, `${p.frame}`));
    item.append(el("div", { class: "coords" }, `${file.name}: ${lat.toFixed(6)}, ${lon.toFixed(6)} ± ${p.radius_m.toFixed(0)} m${p.verified ? " (verified)" : ""}`));
    list.append(item);
  }
  message.textContent = `${sorted.length} frames tracked (track ${track.id.slice(0, 8)}…, NMEA at ${track.links.nmea})`;
}

function priorParams() {
  const on = document.getElementById("prior-on").checked;
  if (!on || !layers.prior) return "";
  const c = layers.prior.getLatLng();
  return `&lat=${c.lat.toFixed(7)}&lon=${c.lng.toFixed(7)}&radius_m=${layers.prior.getRadius()}`;
}

function setPrior(latlng) {
  const radius = Number(document.getElementById("prior-radius").value) || 500;
  if (layers.prior) layers.prior.remove();
  layers.prior = L.circle(latlng, { radius, color: "#7b1fa2", dashArray: "6 4", fillOpacity: 0.05, className: "prior" })
    .addTo(maps.localize);
  document.getElementById("prior-on").checked = true;
  document.getElementById("prior-text").textContent = `${latlng.lat.toFixed(6)}, ${latlng.lng.toFixed(6)} ± ${radius} m`;
}

async function post(name, file, refine) {
  const body = new FormData();
  body.append("image", file);
  const extra = name === "localize" ? `${refine ? "&refine=true" : ""}${priorParams()}` : "";
  return fetch(`${PANELS[name].endpoint}?top_k=5${extra}`, { method: "POST", body, headers: authHeaders() });
}

async function submit(name, file) {
  const message = document.getElementById(`${name}-message`);
  message.className = "message";
  message.textContent = `sending ${file.name}…`;
  try {
    let response = await post(name, file, name === "localize");
    if (response.status === 501) response = await post(name, file, false); // no OpenCV on the server
    const data = await response.json();
    if (response.status === 401 || response.status === 403) askForKey();
    if (!response.ok) {
      message.className = "message error";
      message.textContent = `${data.title || response.status}: ${data.detail || ""} (request ${data.request_id || "?"})`;
      return;
    }
    const t = data.timing_ms;
    message.textContent = `${data.features.length} results in ${t.total.toFixed(0)} ms (inference ${t.inference.toFixed(0)} ms)`;
    if (name === "localize") {
      const query = document.getElementById("localize-query");
      query.src = URL.createObjectURL(file);
      query.hidden = false;
    }
    showResults(name, data);
    if (name === "localize") showExplanations(file, data.features[0]);
  } catch (error) {
    message.className = "message error";
    message.textContent = `request failed: ${error}`;
  }
}

function wireTrack() {
  const drop = document.getElementById("track-drop");
  const input = document.getElementById("track-file");
  input.addEventListener("change", () => input.files.length && runTrack(input.files));
  const folder = document.getElementById("track-folder");
  const images = (files) => [...files].filter((f) => /\.(jpe?g|png|webp|tiff?)$/i.test(f.name));
  folder.addEventListener("change", () => images(folder.files).length && runTrack(images(folder.files)));
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    if (e.dataTransfer.files.length) runTrack(e.dataTransfer.files);
  });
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
    if (!maps.localize) {
      for (const name of Object.keys(basemaps)) makeMap(name).on("moveend", () => loadBasemap(name));
      maps.localize.on("click", (e) => setPrior(e.latlng));
    }
    for (const name of Object.keys(basemaps)) loadBasemap(name);
  } catch (error) {
    status.textContent = `server not ready: ${error}`;
  }
}

wire("localize");
wire("navigate");
wireTrack();
start();
