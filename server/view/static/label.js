"use strict";
// Labelling on the operator page: a label control on each human turn, keys 1-7 (the labels in
// order) and 0 (skip) for the selected turn, j/k or the up/down arrows to select, and the progress.
// A label is POSTed to /label (docs/PROTOCOL.md); the server's "label" event updates every open page.
window.ugotmeLabelling = (view, query, onSelect) => {
  const $ = (id) => document.getElementById(id);
  let state = { enabled: false, reason: "", labels: [], skip: "skip" };
  const done = new Map();  // turn id -> label as stored
  Object.assign(view, { labelling: false, labelled: {}, selected: null, posts: 0, labelErrors: 0,
                        progress: { labelled: 0, total: 0, skipped: 0 } });

  const cards = () => [...document.querySelectorAll("#turns .turn.human")];
  const card = (id) => cards().find((c) => Number(c.dataset.turnId) === id) || null;

  function progress() {
    const ids = cards().map((c) => Number(c.dataset.turnId));
    const labelled = ids.filter((id) => done.has(id)).length;
    const skipped = ids.filter((id) => done.get(id) === state.skip).length;
    view.progress = { labelled, total: ids.length, skipped };
    const p = $("progress");
    p.textContent = labelled + " / " + ids.length + " labelled" + (skipped ? " (" + skipped + " skipped)" : "");
    p.hidden = !state.enabled;
  }

  function show(c) {  // the card's buttons say which label it holds
    const given = done.get(Number(c.dataset.turnId));
    c.dataset.label = given || "";
    c.querySelectorAll(".labelbar button").forEach((b) => b.classList.toggle("on", b.dataset.label === given));
  }

  function apply(id, label) {
    done.set(id, label);
    view.labelled[id] = label;
    const c = card(id);
    if (c) show(c);
    progress();
  }

  function select(c) {
    document.querySelectorAll("#turns .turn.selected").forEach((x) => x.classList.remove("selected"));
    view.selected = null;
    if (!c) return;
    c.classList.add("selected");
    view.selected = Number(c.dataset.turnId);
    c.scrollIntoView({ block: "nearest" });
    onSelect(view.selected);
  }

  async function post(id, label) {
    const c = card(id);
    const note = c && c.querySelector(".label-error");
    try {
      const res = await fetch("label" + query, { method: "POST", headers: { "Content-Type": "application/json" },
                                                 body: JSON.stringify({ turn_id: id, label }) });
      const body = await res.json();
      if (!res.ok || !body.ok) throw new Error(body.message || res.statusText);
      apply(body.label.turn_id, body.label.label);
      view.posts += 1;
      if (note) note.textContent = "";
    } catch (e) {
      view.labelErrors += 1;
      if (note) note.textContent = "not stored: " + e.message;
    }
  }

  function decorate(c, turnId) {  // a human turn's card gets its label control
    const bar = document.createElement("div");
    bar.className = "labelbar";
    [...state.labels, state.skip].forEach((name, i) => {
      const key = name === state.skip ? 0 : i + 1;
      const b = document.createElement("button");
      b.type = "button";
      b.dataset.label = name;
      const num = document.createElement("span");
      num.className = "num";
      num.textContent = String(key);
      b.append(num, document.createTextNode(name));
      b.disabled = !state.enabled;
      b.title = state.enabled ? "label this turn " + name + " (key " + key + ")" : state.reason;
      b.addEventListener("click", (e) => { e.stopPropagation(); select(c); post(turnId, name); });
      bar.appendChild(b);
    });
    const note = document.createElement("span");
    note.className = "label-error";
    bar.appendChild(note);
    c.appendChild(bar);
    c.addEventListener("click", () => select(c));
    show(c);
    progress();
    if (view.mode === "review" && view.selected === null && !done.has(turnId)) select(c);  // the first to do
  }

  function onHello(d) {
    const l = d.labelling || { enabled: false, reason: "this server does not take labels", labels: d.labels || [] };
    state = { enabled: !!l.enabled, reason: l.reason || "", labels: l.labels || [], skip: l.skip || "skip" };
    done.clear();
    view.labelled = {};
    Object.entries(l.done || {}).forEach(([id, label]) => { done.set(Number(id), label); view.labelled[id] = label; });
    view.labelling = state.enabled;
    const s = $("label-status");
    s.textContent = state.enabled
      ? "Label the selected turn: " + state.labels.map((n, i) => (i + 1) + " " + n).join(", ") +
        ", 0 skip; j/k or the arrows select."
      : "Labelling off: " + state.reason;
    s.hidden = false;
    select(null);
    progress();
  }

  function step(delta) {
    const all = cards();
    if (!all.length) return;
    const at = all.findIndex((c) => Number(c.dataset.turnId) === view.selected);
    const next = at < 0 ? (delta > 0 ? 0 : all.length - 1) : Math.min(all.length - 1, Math.max(0, at + delta));
    select(all[next]);
  }

  document.addEventListener("keydown", (e) => {
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    const t = e.target;
    if (t && (t.tagName === "INPUT" || t.tagName === "TEXTAREA" || t.isContentEditable)) return;
    if (e.key === "j" || e.key === "ArrowDown") { step(1); e.preventDefault(); return; }
    if (e.key === "k" || e.key === "ArrowUp") { step(-1); e.preventDefault(); return; }
    if (!/^[0-9]$/.test(e.key) || !state.enabled || view.selected === null) return;
    const k = Number(e.key);
    const name = k === 0 ? state.skip : state.labels[k - 1];
    if (!name) return;
    e.preventDefault();
    post(view.selected, name);
    step(1);  // on to the next turn
  });

  return { onHello, decorate, onLabel: (d) => apply(d.turn_id, d.label), progress };
};
