"""The page at `/`: drop an image, see its pose in the map's 3D view (the report's plotly figure).

With `?image=URL&camera=...&map=...&token=...` the page localizes that image on load (a data: URL
works). Under the map picker it says what the map holds (GET /v1/maps: landmarks, points kept for
landmark matching, stored for refinement, reconstructed, whether it is in metres).
"""

PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>pram serve</title>
<style>
body { font-family: -apple-system, Segoe UI, Helvetica, Arial, sans-serif; margin: 20px auto; max-width: 1100px;
       color: #222; }
#drop { border: 2px dashed #999; border-radius: 8px; padding: 22px; text-align: center; color: #555; }
#drop.over { border-color: #2a7; background: #f3fff8; }
label { margin-right: 14px; } input[type=text] { width: 420px; font-family: monospace; }
#view { height: 560px; } pre { background: #f6f6f6; padding: 8px; overflow-x: auto; }
.fail { color: #a00; } .ok { color: #070; }
</style>
<script src="/static/plotly.min.js"></script>
</head><body>
<h1>pram serve</h1>
<p>
  <label>map <select id="map"></select></label>
  <label>camera <input id="camera" type="text" placeholder="MODEL W H PARAMS..."></label>
  <label>token <input id="token" type="password" style="width:120px"></label>
</p>
<p id="mapinfo"></p>
<div id="drop">drop an image here, or <input id="file" type="file" accept="image/*"></div>
<p id="status">loading the maps...</p>
<pre id="pose"></pre>
<div id="view"></div>
<details><summary>answer</summary><pre id="answer"></pre></details>
<script>
const params = new URLSearchParams(location.search);
const $ = (id) => document.getElementById(id);
if (params.get("token")) $("token").value = params.get("token");
function headers() {
  const t = $("token").value.trim();
  return t ? {"Authorization": "Bearer " + t} : {};
}
function status(text, cls) { const s = $("status"); s.textContent = text; s.className = cls || ""; }
let maps = {};

function describeMap(m) {
  if (!m) return "";
  const n = (v) => v.toLocaleString("en-US");
  return m.landmarks + " landmarks, " + n(m.points_kept) + " points kept for landmark matching, " +
    n(m.points_stored) + " stored for refinement" +
    (m.points_reconstructed != null ? " (of " + n(m.points_reconstructed) + " reconstructed)" : "") +
    (m.metric === true ? "; in metres" : m.metric === false ? "; arbitrary scale" : "");
}

async function showMap(name) {
  $("mapinfo").textContent = describeMap(maps[name]);
  const r = await fetch("/v1/maps/" + encodeURIComponent(name) + "/figure", {headers: headers()});
  if (!r.ok) { status("cannot load the 3D view: " + (await r.text()), "fail"); return; }
  const fig = await r.json();
  await Plotly.newPlot("view", fig.data, fig.layout, {responsive: true});
  if (maps[name] && maps[name].example_camera && !$("camera").value) $("camera").value = maps[name].example_camera;
}

function drawPose(ans) {
  const [w, x, y, z] = ans.qvec, c = ans.center;
  // third row of the world->camera rotation: the viewing direction in map coordinates
  const d = [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)];
  const gd = $("view");
  const m = maps[$("map").value];
  const span = 0.1 * ((m && m.extent) || 10.0);
  const tip = c.map((v, i) => v + span * d[i]);
  const old = (gd.data || []).map((t, i) => t.name && t.name.startsWith("query camera") ? i : -1).filter(i => i >= 0);
  if (old.length) Plotly.deleteTraces(gd, old);
  Plotly.addTraces(gd, [{type: "scatter3d", mode: "lines+markers", name: "query camera",
    x: [c[0], tip[0]], y: [c[1], tip[1]], z: [c[2], tip[2]],
    marker: {size: [9, 2], color: "#ff00ff"}, line: {width: 8, color: "#ff00ff"}}]);
}

async function localize(blob, name) {
  status("localizing " + name + "...");
  const form = new FormData();
  form.append("image", blob, name);
  form.append("camera", $("camera").value);
  form.append("map", $("map").value);
  const r = await fetch("/v1/localize", {method: "POST", body: form, headers: headers()});
  const ans = await r.json();
  $("answer").textContent = JSON.stringify(ans, null, 2);
  if (!r.ok) { status("error " + r.status + ": " + ans.detail, "fail"); document.body.dataset.state = "error"; return; }
  if (!ans.success) { status("not localized: " + ans.reason, "fail"); document.body.dataset.state = "failed"; return; }
  const line = [name, ...ans.qvec, ...ans.tvec].map((v, i) => i ? v.toFixed(6) : v).join(" ");
  $("pose").textContent = line;
  status("localized on landmark " + ans.landmark + " with " + ans.num_inliers + " inliers in " +
         ans.timings_ms.server.toFixed(0) + " ms (confidence " + ans.confidence.toFixed(2) + ")", "ok");
  drawPose(ans);
  document.body.dataset.state = "localized";
}

const drop = $("drop");
drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (e) => {
  e.preventDefault(); drop.classList.remove("over");
  if (e.dataTransfer.files.length) localize(e.dataTransfer.files[0], e.dataTransfer.files[0].name);
});
$("file").addEventListener("change", (e) => {
  if (e.target.files.length) localize(e.target.files[0], e.target.files[0].name);
});
$("map").addEventListener("change", () => { $("camera").value = ""; showMap($("map").value); });

(async () => {
  const r = await fetch("/v1/maps", {headers: headers()});
  if (!r.ok) { status("cannot list the maps (" + r.status + "): set the token", "fail"); return; }
  const listing = await r.json();
  for (const m of listing.maps) {
    maps[m.name] = m;
    const o = document.createElement("option");
    o.value = m.name; o.textContent = m.name + " (" + m.landmarks + " landmarks)";
    $("map").appendChild(o);
  }
  $("map").value = params.get("map") || listing.default;
  if (params.get("camera")) $("camera").value = params.get("camera");
  await showMap($("map").value);
  status("drop an image to localize it");
  if (params.get("image")) {
    const img = await fetch(params.get("image"));
    await localize(await img.blob(), params.get("name") || "query");
  }
})().catch((e) => status("page error: " + e, "fail"));
</script>
</body></html>
"""
