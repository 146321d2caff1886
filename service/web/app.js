// The larpose page: pick or drop an image, POST it to /v1/localize, draw the answer.
// Plain JavaScript, no libraries; it calls only this server's public API.
"use strict";

const SVG_NS = "http://www.w3.org/2000/svg";
const HALF_FOV_RAD = Math.atan(320 / 585); // 7Scenes' camera: 585 px focal, 640 px wide (57 deg view)
const AXIS_NAMES = ["x", "y", "z"];
const $ = (id) => document.getElementById(id);
const state = { model: null, map: null, image: null, sample: null };

class ApiError extends Error {
  constructor(title, detail) {
    super(title);
    this.title = title;
    this.detail = detail;
  }
}

// The JSON body of a response; a problem document (or any failure) becomes an ApiError.
async function readJson(response) {
  const type = response.headers.get("content-type") || "";
  const body = type.includes("json") ? await response.json() : { detail: await response.text() };
  if (!response.ok) throw new ApiError(body.title || `HTTP ${response.status}`, body.detail || "");
  return body;
}

async function getJson(url) {
  return readJson(await fetch(url));
}

function showError(error) {
  const known = error instanceof ApiError;
  $("error-title").textContent = known ? error.title : "Request failed";
  $("error-detail").textContent = known ? error.detail : String(error.message || error);
  $("error").hidden = false;
}

function clearError() {
  $("error").hidden = true;
}

function option(value, text) {
  const element = document.createElement("option");
  element.value = value;
  element.textContent = text;
  return element;
}

async function init() {
  const model = await getJson("/v1/model");
  state.model = model;
  $("bundle").textContent = `bundle ${model.bundle_id} · ${model.scenes.length} scenes · ` +
    `${model.quantized ? "int8" : "float32"} graphs`;
  const iterations = $("iterations");
  iterations.max = model.max_iterations;
  iterations.value = model.default_iterations;
  for (const scene of model.scenes) $("scene").append(option(scene, scene));
  for (const sample of model.samples) {
    const name = sample.file.split("/").pop();
    $("sample").append(option(name, `${sample.scene} (${name})`));
  }
  if (model.scene_map) state.map = await getJson("/v1/model/map");
}

function setImage(blob, name, sample) {
  state.image = { blob, name };
  state.sample = sample;
  const preview = $("preview");
  if (preview.src) URL.revokeObjectURL(preview.src);
  preview.src = URL.createObjectURL(blob);
  preview.alt = `the photo to localize: ${name}`;
  preview.hidden = false;
}

async function pickSample() {
  const name = $("sample").value;
  if (!name) return;
  clearError();
  $("file").value = "";
  try {
    const response = await fetch(`/v1/model/samples/${encodeURIComponent(name)}`);
    if (!response.ok) await readJson(response);
    const sample = state.model.samples.find((s) => s.file.split("/").pop() === name);
    setImage(await response.blob(), name, sample);
  } catch (error) {
    showError(error);
  }
}

function pickFile(file) {
  if (!file) return;
  $("sample").value = "";
  setImage(file, file.name, null);
}

async function localize(event) {
  event.preventDefault();
  clearError();
  if (!state.image) {
    showError(new ApiError("No image", "Choose or drop a photo, or pick one of the bundle's samples."));
    return;
  }
  const params = new URLSearchParams({ iterations: $("iterations").value, trace: "true" });
  const prior = $("prior").value.replace(/\s+/g, "");
  if (prior) params.set("prior_pose", prior);
  if ($("scene").value) params.set("scene", $("scene").value);
  const body = new FormData();
  body.append("image", state.image.blob, state.image.name);
  const button = $("go");
  button.disabled = true;
  $("result").setAttribute("aria-busy", "true");
  try {
    draw(await readJson(await fetch(`/v1/localize?${params}`, { method: "POST", body })));
  } catch (error) {
    showError(error);
  } finally {
    button.disabled = false;
    $("result").setAttribute("aria-busy", "false");
  }
}

// Camera-to-world rotation (w, x, y, z) applied to the camera's forward axis z.
function forward([w, x, y, z]) {
  return [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)];
}

function svg(name, attributes, parent) {
  const element = document.createElementNS(SVG_NS, name);
  for (const [key, value] of Object.entries(attributes)) element.setAttribute(key, value);
  parent.append(element);
  return element;
}

function fixed(values, digits) {
  return values.map((v) => v.toFixed(digits)).join(", ");
}

function angleDeg(q1, q2) {
  const dot = Math.abs(q1.reduce((sum, v, i) => sum + v * q2[i], 0));
  return (2 * Math.acos(Math.min(1, dot)) * 180) / Math.PI;
}

function draw(result) {
  const sceneName = result.scene.name;
  const plan = state.map ? state.map.scenes[sceneName] : undefined;
  const axes = plan ? plan.plan_axes : [0, 1];
  const truth = state.sample && state.sample.t && state.sample.scene === sceneName ? state.sample : null;
  const toPlan = (t) => [t[axes[0]], t[axes[1]]];
  const start = result.start === "prior" ? parsePrior() : result.apr_pose;
  const path = [start, ...result.trace.map((step) => step.pose)].map((p) => toPlan(p.position_m));

  const seen = [...path, toPlan(result.apr_pose.position_m)];
  if (truth) seen.push(toPlan(truth.t));
  if (plan) seen.push(plan.extent_min, plan.extent_max, ...plan.points);
  const xs = seen.map((p) => p[0]);
  const ys = seen.map((p) => p[1]);
  const span = Math.max(Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys), 1);
  const pad = 0.08 * span;
  const x0 = Math.min(...xs) - pad;
  const y1 = Math.max(...ys) + pad;
  const width = Math.max(...xs) - Math.min(...xs) + 2 * pad;
  const height = Math.max(...ys) - Math.min(...ys) + 2 * pad;
  const map = $("map");
  map.replaceChildren();
  map.setAttribute("viewBox", `${x0} ${-y1} ${width} ${height}`);
  const at = ([x, y]) => [x, -y]; // page y grows downwards
  const radius = 0.012 * span;

  if (plan) {
    const [ex, ey] = at([plan.extent_min[0], plan.extent_max[1]]);
    svg("rect", { class: "extent", x: ex, y: ey, width: plan.extent_max[0] - plan.extent_min[0],
      height: plan.extent_max[1] - plan.extent_min[1] }, map);
    const cloud = svg("g", { class: "train" }, map);
    for (const point of plan.points) {
      const [cx, cy] = at(point);
      svg("circle", { cx, cy, r: radius * 0.6 }, cloud);
    }
  }
  const cone = (pose, kind) => {
    const [px, py] = toPlan(pose.position_m);
    const f = forward(pose.quaternion_wxyz);
    const [fx, fy] = toPlan(f);
    const norm = Math.hypot(fx, fy);
    if (norm < 1e-6) return; // looking straight down: no direction on the plan
    const length = 0.12 * span;
    const edge = (angle) => {
      const c = Math.cos(angle), s = Math.sin(angle);
      return at([px + (length * (c * fx - s * fy)) / norm, py + (length * (s * fx + c * fy)) / norm]);
    };
    const [ax, ay] = at([px, py]);
    const [lx, ly] = edge(HALF_FOV_RAD);
    const [rx, ry] = edge(-HALF_FOV_RAD);
    svg("path", { class: `cone ${kind}`, d: `M${ax},${ay} L${lx},${ly} L${rx},${ry} Z` }, map);
  };
  const dot = (pose, kind, r) => {
    const [cx, cy] = at(toPlan(pose.position_m));
    return svg("circle", { class: `marker ${kind}`, cx, cy, r }, map);
  };
  if (truth) {
    const pose = { position_m: truth.t, quaternion_wxyz: truth.q };
    cone(pose, "truth");
    dot(pose, "truth", radius);
  }
  svg("polyline", { class: "trace", points: path.map((p) => at(p).join(",")).join(" ") }, map);
  for (const step of result.trace) dot(step.pose, "trace", radius * 0.5);
  dot(result.apr_pose, "apr", radius);
  if (result.start === "prior") dot(start, "prior", radius);
  cone(result.pose, "pose");
  dot(result.pose, "pose", radius * 1.2);

  $("legend").hidden = false;
  const named = `${AXIS_NAMES[axes[0]]} to the right, ${AXIS_NAMES[axes[1]]} up`;
  let note = plan
    ? `${sceneName}, seen from above (${named}, metres): ${plan.frames} training cameras, dashed box their extent.`
    : `${sceneName}: this bundle has no scene map, so no floor plan (${named}, metres).`;
  if (state.sample && !truth) note += " The server does not show the samples' ground truth (LARPOSE_MODEL_DETAILS).";
  $("map-note").textContent = note;
  facts(result, truth);
  timing(result.timing_ms);
}

function parsePrior() {
  const v = $("prior").value.split(",").map(Number);
  return { position_m: v.slice(0, 3), quaternion_wxyz: v.slice(3, 7) };
}

function facts(result, truth) {
  const c = result.convergence;
  const mb = (bytes) => (bytes == null ? "n/a" : `${(bytes / 1e6).toFixed(1)} MB`);
  const rows = [
    ["Scene", `${result.scene.name}, probability ${(100 * result.scene.confidence).toFixed(1)} % ` +
      `(${result.scene.source})`],
    ["Position", `${fixed(result.pose.position_m, 3)} m`],
    ["Rotation (w, x, y, z)", fixed(result.pose.quaternion_wxyz, 4)],
    ["APR estimate", `${fixed(result.apr_pose.position_m, 3)} m`],
    ["Refinement", `${result.iterations} iterations from the ${result.start === "prior" ? "prior pose" : "APR estimate"}`],
    ["Converged", c.converged === null ? "n/a (no iterations)"
      : `${c.converged ? "yes" : "no"}: last step ${c.last_step_m.toFixed(3)} m / ${c.last_step_deg.toFixed(2)} deg ` +
        `(threshold ${c.max_step_m} m / ${c.max_step_deg} deg)`],
  ];
  if (result.match) {
    const m = result.match;
    rows.push(["Matching", m.accepted
      ? `PnP pose taken: ${m.inliers} inliers of ${m.correspondences} matches, keyframes ${m.views.join(", ")}`
      : `not taken (${m.reason.replaceAll("_", " ")}): the refined pose stands`]);
  }
  if (truth) {
    const d = Math.hypot(...result.pose.position_m.map((v, i) => v - truth.t[i]));
    rows.push(["Error vs ground truth", `${d.toFixed(3)} m / ${angleDeg(result.pose.quaternion_wxyz, truth.q).toFixed(2)} deg`]);
  }
  rows.push(["Memory", `RSS ${mb(result.memory.rss_bytes)}, peak ${mb(result.memory.peak_rss_bytes)}, ` +
    `bundle ${mb(result.memory.bundle_bytes)}`]);
  rows.push(["Request", result.request_id]);
  const list = $("facts");
  list.replaceChildren();
  for (const [term, value] of rows) {
    const dt = document.createElement("dt");
    dt.textContent = term;
    const dd = document.createElement("dd");
    dd.textContent = value;
    list.append(dt, dd);
  }
}

function timing(t) {
  const stages = [["decode", t.decode_ms], ["preprocess", t.preprocess_ms], ["apr", t.apr_ms]];
  if (t.image_encode_ms !== null) stages.push(["image_encode", t.image_encode_ms]);
  t.refine_ms.forEach((ms, i) => stages.push([`refine ${i + 1}`, ms]));
  if (t.match_ms !== null) stages.push(["match", t.match_ms]);
  const total = stages.reduce((sum, [, ms]) => sum + ms, 0) || 1;
  const bar = $("timing");
  const legend = $("timing-legend");
  bar.replaceChildren();
  legend.replaceChildren();
  for (const [name, ms] of stages) {
    const kind = name.split(" ")[0];
    const segment = document.createElement("span");
    segment.className = `stage ${kind}`;
    segment.style.width = `${(100 * ms) / total}%`;
    segment.title = `${name}: ${ms.toFixed(1)} ms`;
    bar.append(segment);
    const item = document.createElement("li");
    item.innerHTML = `<span class="key stage ${kind}"></span>`;
    item.append(`${name} ${ms.toFixed(1)} ms`);
    legend.append(item);
  }
  if (t.detect_ms !== null) {
    // SIFT detection runs beside the graphs: its own time, not a segment of the request's path
    const item = document.createElement("li");
    item.textContent = `detect ${t.detect_ms.toFixed(1)} ms, beside the graphs`;
    legend.append(item);
  }
  bar.setAttribute("aria-label", `total ${t.total_ms.toFixed(1)} ms: ` +
    stages.map(([name, ms]) => `${name} ${ms.toFixed(1)} ms`).join(", "));
}

function wireDrop() {
  const zone = $("drop");
  zone.addEventListener("dragover", (event) => {
    event.preventDefault();
    zone.classList.add("over");
  });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (event) => {
    event.preventDefault();
    zone.classList.remove("over");
    pickFile(event.dataTransfer.files[0]);
  });
}

document.addEventListener("DOMContentLoaded", () => {
  $("form").addEventListener("submit", localize);
  $("sample").addEventListener("change", pickSample);
  $("file").addEventListener("change", () => pickFile($("file").files[0]));
  wireDrop();
  init().catch((error) => {
    $("bundle").textContent = "the model could not be loaded";
    showError(error);
  });
});
