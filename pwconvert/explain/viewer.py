"""`viewer.html`: the bundle's recorded episode as one self-contained interactive page (inline data, no network).

A scrubber (or `#step=N` in the address, or `pwnetViewer.show(N)` from a script) picks a step; the page shows its
scene, the action and a', one similarity bar per prototype (coloured by the sign of W' * sim, the deciding ones
outlined), the deciding prototypes' pictures, the familiarity flag and, for a short feature vector, its values. The numbers are the runtime's, recorded by
`wrap` (explain/replay.py); the page only draws them. Like report.html it records on its root element how many
images decoded and which step it shows, so a headless browser can check it.
"""

from __future__ import annotations

import html
import json
from typing import Any

from PIL import Image

from pwconvert.explain.pictures import CARD_WIDTH, thumbnail
from pwconvert.explain.replay import Recording
from pwconvert.explain.report import data_uri

_STYLE = """
body { font: 14px/1.4 system-ui, sans-serif; color: #222; margin: 1rem auto; max-width: 1180px; padding: 0 1rem; }
h1 { font-size: 1.4rem; margin: 0 0 .2rem; } h2 { font-size: 1rem; margin: 1rem 0 .4rem; } .muted { color: #666; }
main { display: grid; grid-template-columns: minmax(300px, 400px) 1fr; gap: 1.5rem; align-items: start; }
#scene { width: 100%; border: 1px solid #ddd; background: #fafafa; }
.controls { display: flex; gap: .5rem; align-items: center; margin: .4rem 0; } #scrub { flex: 1; }
#timeline { width: 100%; height: 14px; display: block; border: 1px solid #ddd; }
button { font: inherit; padding: .15rem .7rem; }
.flag { display: inline-block; padding: .1rem .6rem; border-radius: 1rem; font-weight: 600; }
.flag.familiar { background: #e3f1e3; color: #1b6e1b; } .flag.unfamiliar { background: #fbe1e1; color: #b01d1d; } .flag.none { background: #eee; }
#action { font-size: 1.25rem; font-weight: 600; } table { border-collapse: collapse; } td, th { padding: .15rem .6rem; text-align: left; }
tr.chosen td { font-weight: 600; background: #eef4fb; } #state { margin-top: .5rem; font-variant-numeric: tabular-nums; }
.bar { display: grid; grid-template-columns: 40% 1fr 7.5rem; gap: .5rem; align-items: center; padding: 2px 0; color: #666; }
.bar .label { overflow: hidden; text-overflow: ellipsis; white-space: nowrap; }
.track { height: 14px; background: #f0f0f0; position: relative; } .fill { position: absolute; left: 0; top: 0; bottom: 0; }
.fill.pos { background: #1f77b4; } .fill.neg { background: #d62728; } .bar .num { font-variant-numeric: tabular-nums; }
.bar.deciding { color: #222; font-weight: 600; } .bar.deciding .track { outline: 2px solid #222; }
#deciding { display: flex; flex-wrap: wrap; gap: .8rem; } figure { margin: 0; width: 240px; } figure img { width: 100%; border: 1px solid #ddd; }
"""

_BODY = """
<main>
<section>
<img id="scene" alt="the scene at this step">
<div class="controls"><button id="play" type="button">play</button><input id="scrub" type="range" min="0" value="0" step="1"
 aria-label="step"><span id="step"></span></div>
<canvas id="timeline" width="400" height="14" title="steps; red: flagged unfamiliar"></canvas>
<p class="muted">Return so far: <b id="return"></b>. Drag the slider, use the arrow keys, or open this page with #step=N.</p>
<table id="state"></table>
</section>
<section>
<div>action: <span id="action"></span> <span id="flag" class="flag"></span></div>
<table id="values"></table>
<h2>Deciding prototype</h2><div id="deciding"></div>
<h2>Similarity to each prototype <span class="muted">(bar: similarity; blue/red: sign of W' &times; similarity)</span></h2>
<div id="bars"></div>
</section>
</main>
"""

_SCRIPT = """
(function () {
  "use strict";
  var data = JSON.parse(document.getElementById("replay-data").textContent);
  var n = data.steps.length, $ = function (id) { return document.getElementById(id); };
  var slider = $("scrub"), timer = null, shown = -1, total = 0;
  var returns = data.steps.map(function (s) { total += s.r; return total; });
  slider.max = String(n - 1);
  $("scene").addEventListener("load", function () {  // small frames (Atari) are enlarged pixel by pixel, not blurred
    this.style.imageRendering = this.naturalWidth < this.clientWidth ? "pixelated" : "auto";
  });
  var rows = data.prototypes.map(function (p) {
    var row = document.createElement("div");
    row.className = "bar";
    row.innerHTML = '<span class="label"></span><span class="track"><span class="fill"></span></span><span class="num"></span>';
    row.querySelector(".label").textContent = p.name + " \\u2192 " + data.actions[p.action];
    row.title = p.name + " drives " + data.actions[p.action] + " with W' " + p.weight;
    $("bars").appendChild(row);
    return row;
  });
  function signed(x) { return (x >= 0 ? "+" : "") + x.toFixed(2); }
  function cell(tag, text) { var c = document.createElement(tag); c.textContent = text; return c; }
  function timeline(at) {
    var canvas = $("timeline"), ctx = canvas.getContext("2d"), w = canvas.width, h = canvas.height;
    ctx.clearRect(0, 0, w, h);
    data.steps.forEach(function (s, i) {
      ctx.fillStyle = s.u ? "#d62728" : "#d8d8d8";
      ctx.fillRect(Math.floor(i * w / n), 0, Math.max(1, Math.ceil(w / n)), h);
    });
    ctx.fillStyle = "#222";
    ctx.fillRect(Math.min(w - 2, Math.floor(at * w / n)), 0, 2, h);
  }
  function show(i) {
    i = Math.max(0, Math.min(n - 1, Math.round(Number(i) || 0)));
    var s = data.steps[i], chosen = data.discrete ? s.a - data.start : -1;
    shown = i;
    $("scene").src = data.scenes[i];
    slider.value = String(i);
    $("step").textContent = "step " + i + " / " + (n - 1);
    $("return").textContent = returns[i].toFixed(2);
    $("action").textContent = data.discrete ? data.actions[chosen]
      : data.actions.map(function (name, k) { return name + " " + s.a[k].toFixed(3); }).join(", ");
    var table = $("values");
    table.textContent = "";
    var head = document.createElement("tr");
    head.appendChild(cell("th", data.discrete ? "action" : "action dimension"));
    head.appendChild(cell("th", "a' (\\u03a3 W' \\u00d7 similarity)"));
    if (!data.discrete) head.appendChild(cell("th", "action"));
    table.appendChild(head);
    data.actions.forEach(function (name, k) {
      var tr = document.createElement("tr");
      if (k === chosen) tr.className = "chosen";
      tr.appendChild(cell("td", name));
      tr.appendChild(cell("td", s.v[k].toFixed(3)));
      if (!data.discrete) tr.appendChild(cell("td", s.a[k].toFixed(3)));
      table.appendChild(tr);
    });
    var state = $("state");
    state.textContent = "";
    if (s.o) {
      var top = document.createElement("tr");
      top.appendChild(cell("th", "observation"));
      top.appendChild(cell("th", "value"));
      state.appendChild(top);
      s.o.forEach(function (x, k) {
        var tr = document.createElement("tr");
        tr.appendChild(cell("td", data.labels[k] || "obs[" + k + "]"));
        tr.appendChild(cell("td", x.toFixed(3)));
        state.appendChild(tr);
      });
    }
    var flag = $("flag");
    if (s.u === null) { flag.className = "flag none"; flag.textContent = "familiarity " + s.f.toFixed(2) + " (no calibration)"; }
    else if (s.u) { flag.className = "flag unfamiliar"; flag.textContent = "UNFAMILIAR: familiarity " + s.f.toFixed(2) + " < " + data.threshold.toFixed(2); }
    else { flag.className = "flag familiar"; flag.textContent = "familiar: " + s.f.toFixed(2) + " \\u2265 " + data.threshold.toFixed(2); }
    rows.forEach(function (row, j) {
      var p = data.prototypes[j], sim = s.s[j], fill = row.querySelector(".fill");
      fill.style.width = (100 * Math.min(sim, data.max_similarity) / data.max_similarity) + "%";
      fill.className = "fill " + (p.weight * sim >= 0 ? "pos" : "neg");
      row.querySelector(".num").textContent = sim.toFixed(2) + " (" + signed(p.weight * sim) + ")";
      row.classList.toggle("deciding", s.d.indexOf(j) >= 0);
    });
    var deciding = $("deciding");
    deciding.textContent = "";
    s.d.forEach(function (j) {
      var p = data.prototypes[j], figure = document.createElement("figure"), img = document.createElement("img");
      img.src = p.image;
      img.alt = p.name;
      figure.appendChild(img);
      figure.appendChild(cell("figcaption", p.name + " \\u2192 " + data.actions[p.action] + " (similarity " + s.s[j].toFixed(2) + ")"));
      deciding.appendChild(figure);
    });
    timeline(i);
    document.documentElement.setAttribute("data-step", String(i));
    return i;
  }
  function fromHash() {
    var m = /step=(\\d+)/.exec(location.hash);
    return m ? Number(m[1]) : 0;
  }
  function stop() { if (timer !== null) { clearInterval(timer); timer = null; $("play").textContent = "play"; } }
  slider.addEventListener("input", function () { stop(); show(slider.value); history.replaceState(null, "", "#step=" + shown); });
  window.addEventListener("hashchange", function () { show(fromHash()); });
  document.addEventListener("keydown", function (e) {
    if (e.key === "ArrowRight" || e.key === "ArrowLeft") { stop(); show(shown + (e.key === "ArrowRight" ? 1 : -1)); e.preventDefault(); }
  });
  $("play").addEventListener("click", function () {
    if (timer !== null) { stop(); return; }
    if (shown >= n - 1) show(0);
    $("play").textContent = "pause";
    timer = setInterval(function () { if (shown >= n - 1) stop(); else show(shown + 1); }, 1000 / data.fps);
  });
  window.pwnetViewer = { show: show, steps: n };
  show(fromHash());
  window.addEventListener("load", function () {
    var images = Array.prototype.slice.call(document.images);
    var decoded = images.filter(function (img) { return img.complete && img.naturalWidth > 0; }).length;
    document.documentElement.setAttribute("data-images", decoded + "/" + images.length);
  });
})();
"""


def viewer_data(meta: dict[str, Any], recording: Recording, images: dict[str, Image.Image]) -> dict[str, Any]:
    """What the page draws: the bundle's actions and prototypes (pictures inline) and the recorded steps."""
    familiarity = meta.get("familiarity") or {}
    return {
        "discrete": meta["action_space"]["type"] == "discrete",
        "start": meta["action_space"].get("start", 0),
        "actions": [a["name"] for a in meta["actions"]],
        "labels": meta["env"].get("observation_labels") or [],
        "prototypes": [
            {"name": p["name"], "action": p["action"], "weight": p["weight"], "image": data_uri(thumbnail(images[p["image"]], CARD_WIDTH))}
            for p in meta["prototypes"]
        ],
        "max_similarity": meta["model"]["max_similarity"],
        "threshold": familiarity.get("threshold"),
        "fps": recording.fps,
        "steps": recording.steps,
        "scenes": recording.scenes,
    }


def render_viewer(meta: dict[str, Any], recording: Recording, images: dict[str, Image.Image]) -> str:
    """The page for bundle.json `meta` and its recorded episode; `images` maps each prototype's image path to its picture."""
    e = html.escape
    summary = recording.summary()
    ending = "the episode ended" if summary["ended"] else f"cut at {summary['steps']} steps"
    # JSON inside <script>: "</" would close the element early
    payload = json.dumps(viewer_data(meta, recording, images), separators=(",", ":")).replace("</", "<\\/")
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{e(meta['name'])}: episode viewer</title>
<style>{_STYLE}</style></head><body>
<h1>{e(meta['name'])}: why the agent acts, step by step</h1>
<p class="muted">{e(meta['env']['id'])}, episode seed {summary['seed']}: {summary['steps']} steps ({ending}), return {summary['return']:.2f};
{'rendered frames' if recording.rendered else 'the observation as the agent sees it'}. Every number is the bundle's own
(<code>bundle.explain(obs)</code>); the prototypes and the fidelity are in <a href="report.html">report.html</a>.</p>
{_BODY}
<script id="replay-data" type="application/json">{payload}</script>
<script>{_SCRIPT}</script>
</body></html>
"""
