"use strict";
// The operator view: one EventSource stream (events: hello, frame, turn, reset, figures, label;
// fields in docs/PROTOCOL.md). The same page reviews a recorded session (hello's mode "review"):
// the turns in order, and the selected turn's recorded frames (GET frame?i=N) with the faces it used.
// window.ugotmeView counts what was drawn, for people and tests alike.
(() => {
  const $ = (id) => document.getElementById(id);
  const token = new URLSearchParams(location.search).get("token");
  const query = token ? "?token=" + encodeURIComponent(token) : "";
  const view = window.ugotmeView = {
    connected: false, frames: 0, lastSeq: null, boxes: 0, active: false, focus: false,
    turns: 0, resets: 0, figures: 0, untrained: [], mode: null, review: null,
  };
  const turnsById = new Map();  // review: turn id -> its turn event (frames, faces used)
  let shown = { turn: null, at: 0 };  // review: the selected turn and the frame shown of its window
  const labelling = window.ugotmeLabelling(view, query, (id) => showTurnFrames(id, null));
  const img = $("frame");
  const canvas = $("overlay");
  let pendingVision = null, pendingWhole = null;

  function el(tag, cls, text) {
    const node = document.createElement(tag);
    if (cls) node.className = cls;
    if (text !== undefined) node.textContent = text;  // never innerHTML: the text is the speaker's
    return node;
  }

  function fixed(x, digits) {
    return typeof x === "number" && isFinite(x) ? x.toFixed(digits) : "-";
  }

  function clock(epochSeconds) {  // a time.time() stamp as this browser's time of day
    return new Date(epochSeconds * 1000).toLocaleTimeString();
  }

  // What the untrained components mean for the answers: only the face path (face encoder, MTCNN)
  // untrained, and a turn answered without faces (used_faces false): they did not answer.
  function warnUntrained(names, usedFaces) {
    if (!names || !names.length) return;
    view.untrained = names;
    const box = $("untrained");
    const faceOnly = names.every((n) => n === "face_encoder" || n.startsWith("mtcnn_"));
    let meaning = " The emotions shown are NOT meaningful until a trained bundle is served.";
    if (faceOnly && usedFaces === false) {
      meaning = " Not used for the answers: they come from text alone, through the trained text encoder and fusion.";
    } else if (faceOnly && usedFaces === undefined) {
      meaning = " They reach the answers only where faces are fused (each turn shows whether it used faces).";
    }
    box.textContent = "Untrained components in this bundle: " + names.join(", ") + "." + meaning;
    box.hidden = false;
  }

  function inside(box, region) {  // the box's centre lies in the region
    const cx = (box[0] + box[2]) / 2, cy = (box[1] + box[3]) / 2;
    return cx >= region[0] && cx <= region[2] && cy >= region[1] && cy <= region[3];
  }

  function label(ctx, text, x, y, line) {  // text on a dark strip above the box, readable on any face
    const w = ctx.measureText(text).width + 2 * line, h = 7 * line;
    const top = Math.max(0, y - h);
    const colour = ctx.fillStyle;
    ctx.fillStyle = "rgba(0, 0, 0, 0.6)";
    ctx.fillRect(x, top, w, h);
    ctx.fillStyle = colour;
    ctx.fillText(text, x + line, top + h - 1.5 * line);
  }

  function drawOverlay(vision, whole) {
    canvas.width = img.naturalWidth;
    canvas.height = img.naturalHeight;
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    view.boxes = 0; view.active = false; view.focus = false; view.wholeBoxes = 0;
    if (!vision) return;
    const sx = canvas.width / vision.width, sy = canvas.height / vision.height;
    const line = Math.max(2, Math.round(canvas.width / 400));
    ctx.font = (6 * line) + "px sans-serif";
    if (vision.focus && whole) {  // faces the focus pass did not search: from the last whole-frame pass
      ctx.setLineDash([line, 2 * line]);
      ctx.strokeStyle = ctx.fillStyle = "#ffd54a"; ctx.lineWidth = line;
      whole.faces.filter((f) => !inside(f.box, vision.focus)).forEach((face) => {
        const [x1, y1, x2, y2] = face.box;
        ctx.strokeRect(x1 * sx, y1 * sy, (x2 - x1) * sx, (y2 - y1) * sy);
        label(ctx, "frame " + whole.seq, x1 * sx, y1 * sy, line);
        view.wholeBoxes += 1;
      });
      ctx.setLineDash([]);
    }
    if (vision.focus) {
      const [x1, y1, x2, y2] = vision.focus;
      ctx.setLineDash([4 * line, 3 * line]);
      ctx.strokeStyle = "#4fc3f7"; ctx.lineWidth = line;
      ctx.strokeRect(x1 * sx, y1 * sy, (x2 - x1) * sx, (y2 - y1) * sy);
      ctx.setLineDash([]);
      view.focus = true;
    }
    vision.faces.forEach((face, i) => {
      const [x1, y1, x2, y2] = face.box;
      const active = i === vision.active;
      ctx.strokeStyle = ctx.fillStyle = active ? "#3ddc84" : "#ffd54a";
      ctx.lineWidth = active ? 2 * line : line;
      ctx.strokeRect(x1 * sx, y1 * sy, (x2 - x1) * sx, (y2 - y1) * sy);
      const text = (active ? "speaker " : "") + fixed(face.score, 2);
      label(ctx, text, x1 * sx, y1 * sy, line);
      view.boxes += 1;
      view.active = view.active || active;
    });
  }

  img.addEventListener("load", () => {
    if (pendingVision && !pendingVision.width) {  // review: the recorded boxes are in the frame's own pixels
      pendingVision.width = img.naturalWidth;
      pendingVision.height = img.naturalHeight;
    }
    drawOverlay(pendingVision, pendingWhole);
    view.frames += 1;
  });

  function onFrame(d) {
    pendingVision = d.vision;
    pendingWhole = d.whole;
    view.lastSeq = d.seq;
    img.src = "data:image/jpeg;base64," + d.jpeg;
    const v = d.vision;
    let faces = "no faces yet";
    if (v) {
      faces = v.faces.length + " face(s)" + (v.focus ? " in the focus region" : "") +
        (v.seq !== d.seq ? " (from frame " + v.seq + ")" : "");
      if (v.focus && d.whole) faces += "; outside it, faces of whole-frame pass " + d.whole.seq;
    }
    $("frame-info").textContent = "frame " + d.seq + " received " + clock(d.received_at) + "; " + faces +
      (d.reencoded ? "; raw frame shown as JPEG" : "");
  }

  // Review: show frame `at` of the turn's window, with the boxes of the faces the turn used in it.
  function showTurnFrames(id, at) {
    const d = turnsById.get(id);
    if (view.mode !== "review" || !d) return;
    const frames = d.frames || [];
    const used = d.result.faces_used || [];
    if (at === null) {  // a newly selected turn: its first frame with a used face, else its first
      at = Math.max(0, frames.findIndex((f) => used.some((u) => u.seq === f[1] && u.timestamp === f[2])));
    }
    shown = { turn: id, at };
    if (!frames.length) {
      $("frame-pos").textContent = "no recorded frame in turn " + id + "'s window";
      view.review.frame = null;
      return;
    }
    const [i, seq, stamp] = frames[at];
    const faces = used.filter((u) => u.seq === seq && u.timestamp === stamp);
    pendingVision = { seq, faces: faces.map((u) => ({ box: u.box, score: u.score })),
                      active: faces.length ? 0 : null, focus: null };
    pendingWhole = null;
    view.lastSeq = seq;
    view.review.frame = { turn: id, index: i, seq, faces: faces.length };
    img.src = "frame?i=" + i + (token ? "&token=" + encodeURIComponent(token) : "");
    $("frame-pos").textContent = "turn " + id + ": frame " + (at + 1) + " / " + frames.length + " (seq " + seq +
      ", " + (faces.length ? faces.length + " face(s) used" : "no face used") + ")";
    $("frame-info").textContent = "recorded frame " + seq + ", stamp " + fixed(stamp, 2) + " s";
  }

  function stepFrame(delta) {
    const d = turnsById.get(shown.turn);
    if (!d || !(d.frames || []).length) return;
    showTurnFrames(shown.turn, Math.min(d.frames.length - 1, Math.max(0, shown.at + delta)));
  }

  function bars(labels, probs, chosen) {
    const grid = el("div", "bars");
    labels.forEach((label) => {
      const p = probs[label] || 0;
      const mark = label === chosen ? " chosen" : "";
      const track = el("div", "track" + mark);
      const bar = el("div", "bar");
      bar.style.width = (100 * p).toFixed(1) + "%";
      bar.dataset.label = label;
      bar.dataset.p = String(p);
      track.appendChild(bar);
      grid.append(el("span", "label" + mark, label), track, el("span", "value", p.toFixed(2)));
    });
    return grid;
  }

  function onTurn(d) {
    const r = d.result;
    const item = el("li", "turn " + (d.from_robot ? "robot" : "human"));
    item.dataset.turnId = String(r.turn_id);
    const who = d.from_robot ? "robot" : (d.speaker || "human");
    item.append(el("div", "who", who + " \u00b7 turn " + r.turn_id + " \u00b7 answered " + clock(d.answered_at) +
                   " (" + fixed(1000 * (d.answered_at - d.received_at), 0) + " ms)"),
                el("p", "text", d.text));
    if (r.emotion) {
      const answer = el("div", "answer");
      const anim = (r.expression || "-").split("/").pop();
      answer.append(el("strong", null, r.emotion), document.createTextNode(" \u2192 play " + anim));
      const labels = view.labels && view.labels.length ? view.labels : Object.keys(r.probabilities);
      item.append(answer, bars(labels, r.probabilities, r.emotion));
      const t = r.timings;
      const vision = (t.vision_wait_ms || 0) + (t.vision_tail_ms || 0);
      const faces = r.used_faces ? r.face_frames + " face frames of " + r.frames_in_window : "text only";
      item.append(el("div", "timings", "server " + fixed(t.total_ms, 0) + " ms (text " +
        fixed(t.text_encoder_ms, 0) + ", fusion " + fixed(t.fusion_ms, 0) + ", vision " + fixed(vision, 0) +
        "); " + faces));
    } else {
      item.append(el("div", "timings", "context only: no inference"));
    }
    if (r.notes && r.notes.length) {
      const notes = el("ul", "notes");
      r.notes.forEach((n) => notes.appendChild(el("li", null, n)));
      item.appendChild(notes);
    }
    warnUntrained(r.untrained_components, r.from_robot ? undefined : r.used_faces);
    if (view.mode === "review") {
      turnsById.set(r.turn_id, d);
      $("turns").append(item);
    } else {
      $("turns").prepend(item);
    }
    if (!d.from_robot) labelling.decorate(item, r.turn_id);
    view.turns += 1;
  }

  function onReset() {
    $("turns").prepend(el("li", "reset", "\u2014 new dialogue \u2014"));
    view.resets += 1;
  }

  function onFigures(d) {
    const s = d.per_s, lat = d.turn_latency_ms, v = d.view;
    $("f-received").textContent = fixed(s.received, 1);
    $("f-decoded").textContent = fixed(s.decoded, 1);
    $("f-strided").textContent = fixed(s.strided, 1);
    $("f-dropped").textContent = fixed(s.dropped, 1);
    $("f-latency").textContent = lat.count ? fixed(lat.p50, 0) + " / " + fixed(lat.p95, 0) + " ms (" + lat.count + " turns)" : "-";
    $("f-cpu").textContent = fixed(d.cpu_cores, 2);
    $("f-load").textContent = fixed(d.load_1min, 2);
    $("f-turns").textContent = String(d.totals.turns_served);
    $("f-view").textContent = v.connected + " / " + v.events_dropped;
    view.figures += 1;
  }

  const handlers = { frame: onFrame, turn: onTurn, reset: onReset, figures: onFigures, label: labelling.onLabel };
  const source = new EventSource("events" + query);
  source.addEventListener("hello", (e) => {
    const d = JSON.parse(e.data);
    view.labels = d.labels;
    view.mode = d.mode;
    const review = d.mode === "review";
    view.review = review ? { ...d.review, frame: null } : null;
    $("bundle").textContent = review
      ? "review of session " + d.review.session + " \u00b7 " + d.review.turns + " turns, " + d.review.frames +
        " frames \u00b7 recorded by " + d.server + ", bundle " + d.bundle_version
      : d.server + " \u00b7 bundle " + d.bundle_version + " \u00b7 " + d.mode;
    $("figures-box").hidden = review;
    $("frame-nav").hidden = !review;
    $("order").textContent = review ? "(in order)" : "(newest first)";
    if (view.connected) $("conn").textContent = review ? "connected" : "live";
    if (review) $("frame-info").textContent = "select a turn to see its recorded frames";
    warnUntrained(d.untrained_components);
    $("turns").replaceChildren();  // a reconnect replays the dialogue: start the list afresh
    turnsById.clear();
    view.turns = 0; view.resets = 0;
    labelling.onHello(d);
  });
  Object.entries(handlers).forEach(([name, fn]) => {
    source.addEventListener(name, (e) => fn(JSON.parse(e.data)));
  });
  source.onopen = () => {
    view.connected = true;
    $("conn").textContent = view.mode === "review" ? "connected" : "live"; $("conn").className = "conn on";
  };
  $("prev-frame").addEventListener("click", () => stepFrame(-1));
  $("next-frame").addEventListener("click", () => stepFrame(1));
  document.addEventListener("keydown", (e) => {
    if (view.mode !== "review" || e.ctrlKey || e.metaKey || e.altKey) return;
    if (e.key === "[" || e.key === "ArrowLeft") { stepFrame(-1); e.preventDefault(); }
    if (e.key === "]" || e.key === "ArrowRight") { stepFrame(1); e.preventDefault(); }
  });
  source.onerror = () => {
    view.connected = false;
    $("conn").textContent = "reconnecting"; $("conn").className = "conn off";
  };
})();
