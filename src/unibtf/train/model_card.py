"""MODEL_CARD.md: the record that ships beside trained weights.

`write_model_card` reads the training records that `UniversalCodec.save` stored in each
model's JSON (command, data, recipe, steps, time, hardware, per-material validation
MSE x 1e4) and writes them as one markdown page, so that shipped weights never travel
without their measured validation figures and the command that produced them. Paths and
command lines go through `unibtf.record_paths`, so a card never names the machine a
record was made on (an absolute database path prints as ``data/db``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..atomic import atomic_write_text
from ..record_paths import portable_command, portable_path

__all__ = ["write_model_card", "model_card_markdown"]


def _record(path: Path) -> dict:
    from ..model.codec import model_paths, read_codec_record

    record = read_codec_record(path)
    record["_path"] = model_paths(path)[1]
    return record


MAX_MATERIAL_COLUMNS = 10
"""Up to this many validation materials the summary has a column each; beyond, a column per
source and sampling (`material_group`) and a per-material table below it."""


def material_group(name: str) -> str:
    """The source and sampling a database material's name carries (``docs/synth.md``):
    ``fabric12`` -> ``synth rings81``, ``fabric12-mitsuba-sparse300`` -> ``mitsuba
    sparse300``; a name outside that scheme -> ``other``."""
    import re

    m = re.fullmatch(r"[a-z]+\d+((?:-[a-z0-9]+)*)", name)
    if m is None:
        return "other"
    parts = [p for p in m.group(1).split("-") if p]
    source = "mitsuba" if "mitsuba" in parts else "synth"
    rest = [p for p in parts if p != "mitsuba"]
    return f"{source} {rest[0] if len(rest) == 1 else 'rings81' if not rest else 'other'}"


def model_card_markdown(models: list[str | os.PathLike], title: str = "unibtf shipped weights",
                        preamble: str = "") -> str:
    """The model card (Markdown) of the saved codecs ``models``."""
    records = [_record(Path(m)) for m in models]
    out = [f"# {title}", ""]
    if preamble:
        out += [preamble.strip(), ""]
    names = []
    for r in records:
        t = r.get("training", {})
        names.append(sorted(t.get("validation_mse_x1e4", {})))
    materials = sorted(set().union(*names)) if names else []
    grouped = len(materials) > MAX_MATERIAL_COLUMNS
    columns = sorted({material_group(m) for m in materials}) if grouped else materials
    # summary table
    out += ["## Validation (held-out materials, never seen in training)", "",
            "MSE x 10^4 on preprocessed values at all measured pairs (docs/conventions.md, "
            "Reported errors), "
            "on the fixed random validation texels given per model"
            + (": the mean per source and sampling (the material name's suffix), each "
               "material below." if grouped else "."), ""]
    header = ["model", "k", "steps", "epochs", "train min", *columns, "mean"]
    out += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in records:
        t = r.get("training", {})
        per = t.get("validation_mse_x1e4", {})
        row = [r["_path"].stem, str(r["config"]["latent_size"]), str(t.get("steps", "")),
               f"{t.get('epochs', 0):.1f}", f"{t.get('train_seconds', 0) / 60:.1f}"]
        if grouped:
            for g in columns:
                vals = [v for m, v in per.items() if material_group(m) == g]
                row.append(f"{sum(vals) / len(vals):.0f} ({len(vals)})" if vals else "")
        else:
            row += [f"{per[m]:.0f}" if m in per else "" for m in materials]
        row.append(f"{t.get('final_validation_mse_x1e4', float('nan')):.0f}")
        out.append("| " + " | ".join(row) + " |")
    out.append("")
    if grouped:
        stems = [r["_path"].stem for r in records]
        out += ["### Per material", "", "| material | " + " | ".join(stems) + " |",
                "|---|" + "---:|" * len(stems)]
        for m in materials:
            cells = [r.get("training", {}).get("validation_mse_x1e4", {}).get(m)
                     for r in records]
            out.append(f"| {m} | " + " | ".join("" if c is None else f"{c:.0f}"
                                              for c in cells) + " |")
        out.append("")
    for r in records:
        t = r.get("training", {})
        out += [f"## {r['_path'].stem}", ""]
        out += [f"- config: `{json.dumps(r['config'])}`",
                f"- preprocessing: `{json.dumps(r['preprocessing'])}`",
                f"- recipe: `{t.get('recipe', '')}` "
                f"(`{json.dumps(t.get('recipe_fields', {}))}`)",
                f"- data: `{portable_path(t.get('database', ''))}` (train split; validation = "
                f"index 12 of each class)",
                *([f"- trained on: {_selection_line(t['selection'])}"]
                  if t.get("selection") else []),
                f"- steps {t.get('steps')}, epochs {t.get('epochs', 0):.2f}, training time "
                f"{t.get('train_seconds', 0) / 60:.1f} min, stopped by time budget: "
                f"{t.get('stopped_by_time_budget')}",
                f"- final train {t.get('loss', 'l1').upper()} "
                f"{t.get('final_train_loss', t.get('final_train_loss_l1', float('nan'))):.4f}, "
                f"validation L1 {t.get('final_validation_l1', float('nan')):.4f}, "
                f"validation MSE x 1e4 {t.get('final_validation_mse_x1e4', float('nan')):.1f} "
                f"({t.get('validation_texels_per_material')} texels per material)",
                f"- date {t.get('date', '')}, hardware: {t.get('hardware', '')}",
                *([_parent_line(t["parent"])] if t.get("parent") else []),
                f"- command: `{portable_command(t.get('command', ''))}`", ""]
    return "\n".join(out)


def _parent_line(parent: dict) -> str:
    """The card's line on a fine-tuned model's ``--init`` parent: a trainer run (its steps,
    database and validation), or a start made otherwise (what made it, where recorded)."""
    name = portable_path(parent.get("model") or "")
    if parent.get("steps") is None:
        made = parent.get("made_by") or "not a trainer run: see the preamble"
        return f"- parent model (--init): {name} ({made})"
    return (f"- parent model (--init): {name} ({parent.get('steps')} steps on "
            f"`{portable_path(parent.get('database') or '')}`, validation MSE x 1e4 "
            f"{parent.get('final_validation_mse_x1e4')})")


def write_model_card(models: list[str | os.PathLike], out_path: str | os.PathLike,
                     title: str = "unibtf shipped weights", preamble: str = "") -> Path:
    """Write the model card for ``models`` (paths of saved codecs) to ``out_path``; atomic."""
    out_path = Path(out_path)
    atomic_write_text(out_path, model_card_markdown(models, title, preamble) + "\n")
    return out_path


def _selection_line(sel: dict) -> str:
    """What a run trained on: its selection and the train materials per source/sampling."""
    asked = "; ".join(f"{k} {', '.join(sel[k])}" for k in ("sources", "classes", "samplings")
                      if sel.get(k)) or "the whole database"
    held = ", ".join(f"{k} {v}" for part in ("sources_held", "samplings_held")
                     for k, v in (sel.get(part) or {}).items())
    return f"{asked} ({sel.get('train_materials')} train materials: {held})"

