"""`report.html`: the bundle's global explanation as one self-contained page (images embedded, no network).

The prototype sheet, every prototype with its picture, action, weight and how it was chosen, the decision rule,
fidelity and reward against the black box, the unfamiliar-state calibration and the provenance. A small inline
script records on the root element how many images decoded, so a headless browser can check the page.
"""

from __future__ import annotations

import base64
import html
import io
from typing import Any

from PIL import Image

from pwconvert.explain.card import FIDELITY_NOTE, describe_selection, fidelity_rows, latent_text, training_text

_STYLE = """
body { font: 15px/1.45 system-ui, sans-serif; color: #222; margin: 2rem auto; max-width: 1100px; padding: 0 1rem; }
h1 { font-size: 1.6rem; margin-bottom: .2rem; } h2 { font-size: 1.2rem; margin-top: 2rem; border-bottom: 1px solid #ddd; }
.muted { color: #666; } table { border-collapse: collapse; } td, th { padding: .3rem .8rem; border-bottom: 1px solid #eee; text-align: left; }
.cards { display: flex; flex-wrap: wrap; gap: 1rem; } .card { max-width: 100%; border: 1px solid #ddd; border-radius: 6px; padding: .5rem; }
.card img { max-width: 100%; display: block; } .sheet { max-width: 100%; border: 1px solid #ddd; } .pos { color: #1f77b4; } .neg { color: #d62728; }
code { background: #f4f4f4; padding: 0 .25rem; }
"""

_CHECK = """
window.addEventListener("load", function () {
  var images = Array.prototype.slice.call(document.images);
  var decoded = images.filter(function (img) { return img.complete && img.naturalWidth > 0; }).length;
  document.documentElement.setAttribute("data-images", decoded + "/" + images.length);
});
"""


def data_uri(image: Image.Image) -> str:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def render_report(meta: dict[str, Any], images: dict[str, Image.Image], sheet: str) -> str:
    """The page for bundle.json `meta`; `images` maps each prototype's image path (and `sheet`) to its picture."""
    e = html.escape
    evaluation = meta["metrics"].get("evaluation") or {}
    familiarity = meta.get("familiarity") or {}
    cards = []
    for i, proto in enumerate(meta["prototypes"]):
        weight_class = "pos" if proto["weight"] >= 0 else "neg"
        cards.append(
            f'<div class="card"><img alt="{e(proto["name"])}" src="{data_uri(images[proto["image"]])}">'
            f'<div><b>{i}. {e(proto["name"])}</b></div><div>drives <b>{e(meta["actions"][proto["action"]]["name"])}</b> '
            f'with <span class="{weight_class}">W\' {proto["weight"]:+g}</span></div>'
            f'<div class="muted"><code>{e(describe_selection(proto))}</code></div></div>'
        )
    rows = [(name.replace("**", ""), value.replace("**", "")) for name, value in fidelity_rows(meta)]
    if evaluation and "unfamiliar_rate" in evaluation:
        rows.append(("states flagged unfamiliar in the evaluation episodes", f"{100 * evaluation['unfamiliar_rate']:.1f}%"))
    table = "".join(f"<tr><td>{e(k)}</td><td>{e(v)}</td></tr>" for k, v in rows)
    source = meta["source_agent"]
    calibration = (
        f"<p>A state is flagged <b>unfamiliar</b> when its mean similarity to the prototypes is below "
        f"{familiarity['threshold']:.3f}, the {100 * familiarity['calibration_quantile']:.1f}% quantile over "
        f"{familiarity['calibration_states']} held-out states (target: at most {100 * familiarity['target_rate']:.0f}% of "
        "in-distribution states). Unfamiliar states are where the agent's behaviour is least predictable.</p>"
        if familiarity else ""
    )
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{e(meta['name'])}: interpretable agent report</title>
<style>{_STYLE}</style><script>{_CHECK}</script></head><body>
<h1>{e(meta['name'])}: an interpretable {e(meta['env']['id'])} agent</h1>
<p class="muted">Prototype-Wrapper Network made by pwconvert {e(meta['pwconvert_version'])} from <code>{e(source['file'])}</code>
({e(source['format'])}; latent z: {e(latent_text(source)).replace('`', '')}).</p>
<p>Every decision is explained by construction: for each action, the similarity of the current state to that action's
prototypes, weighted by W', gives the action's score. The agent acts because the state looks like these prototypes.</p>
<h2>Prototypes by action</h2>
<img class="sheet" alt="prototype sheet" src="{data_uri(images[sheet])}">
<div class="cards">{''.join(cards)}</div>
<h2>Fidelity and reward</h2>
<p>{e(FIDELITY_NOTE)}</p>
<table>{table}</table>
<h2>Unfamiliar states</h2>
{calibration}
<h2>Provenance</h2>
<p>Black box sha256 <code>{e(source['sha256'])}</code>; {meta['data']['episodes']} episodes ({meta['data']['states']} states) of data,
seed {meta['data']['seed']}; training: {e(training_text(meta['training']))}. Check the bundle with <code>pwconvert validate</code>.</p>
</body></html>
"""
