// calib view: the page. Hand-written SVG (no library, no network): a top view of the array with
// each sensor's field, and a 3-D view of the workspace to turn with the mouse. Messages come
// over the websocket in SI units (calib-view/1: m, T, s); this page shows mm, µT and ms.
"use strict";
(function () {
  const NS = "http://www.w3.org/2000/svg";
  const TRAIL = 150;  // positions kept in the fading trail
  const view = {
    framesReceived: 0, lastFrameTime: null, lastStreamTime: null, sensors: 0, connected: false, dropped: 0,
    messages: 0, state: null, setup: null, progress: null, lastFrame: null,
  };
  window.calibView = view;

  const token = new URLSearchParams(location.search).get("token");
  const $ = (id) => document.getElementById(id);
  let setup = null, geo = null, trail = [], ws = null, retry = 500;
  const cam = { az: -0.65, el: 0.95, zoom: 1.0 };

  // ------------------------------------------------------------------ helpers
  function el(tag, attrs, parent) {
    const e = document.createElementNS(NS, tag);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  }
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const mm = (x) => (x * 1e3).toFixed(1);
  const pos = (p) => p ? "(" + p.map(mm).join(", ") + ") mm" : "—";
  const ax = (u) => u ? "axis (" + u.map((a) => a.toFixed(2)).join(", ") + ")" : "";
  const uT = (b) => (b * 1e6 < 10 ? (b * 1e6).toFixed(1) : (b * 1e6).toFixed(0)) + " µT";
  function text(id, s, cls) {
    const e = $(id);
    e.textContent = s;
    if (cls !== undefined) e.className = cls;
  }
  function level(b) {  // |b| on the log scale of the colours, 0..1
    if (!setup || !(b > 0)) return 0;
    const lo = setup.field_range_T[0], hi = setup.field_range_T[1];
    return Math.max(0, Math.min(1, Math.log(Math.max(b, lo) / lo) / Math.log(hi / lo)));
  }
  function fmtTime(s) {
    if (s === null || s === undefined) return "—";
    if (s < 90) return s.toFixed(0) + " s";
    if (s < 5400) return (s / 60).toFixed(1) + " min";
    return (s / 3600).toFixed(1) + " h";
  }

  // ------------------------------------------------------------------ the array, top view
  function buildPlan() {
    const svg = $("plan");
    while (svg.firstChild) svg.removeChild(svg.firstChild);
    const pl = setup.plane, o = pl.origin_m;
    const pts = setup.sensors.map((s) => {
      const d = sub(s.position_m, o);
      return [dot(d, pl.e1) * 1e3, -dot(d, pl.e2) * 1e3];  // mm; SVG's y runs down
    });
    let pitch = Infinity;
    for (let i = 0; i < pts.length; i++) for (let j = i + 1; j < pts.length; j++)
      pitch = Math.min(pitch, Math.hypot(pts[i][0] - pts[j][0], pts[i][1] - pts[j][1]));
    if (!isFinite(pitch) || pitch <= 0) pitch = 40;
    const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
    const x0 = Math.min(...xs) - pitch * 0.7, x1 = Math.max(...xs) + pitch * 0.7;
    const y0 = Math.min(...ys) - pitch * 0.7, y1 = Math.max(...ys) + pitch * 0.7;
    svg.setAttribute("viewBox", [x0, y0, x1 - x0, y1 - y0].map((v) => v.toFixed(2)).join(" "));
    const fs = pitch / 8;
    el("line", { x1: x0 + pitch * 0.15, y1: y1 - pitch * 0.15, x2: x0 + pitch * 0.65, y2: y1 - pitch * 0.15, class: "axis-line" }, svg);
    el("line", { x1: x0 + pitch * 0.15, y1: y1 - pitch * 0.15, x2: x0 + pitch * 0.15, y2: y1 - pitch * 0.65, class: "axis-line" }, svg);
    const lx = el("text", { x: x0 + pitch * 0.7, y: y1 - pitch * 0.1, class: "axis-label", "font-size": fs }, svg);
    lx.textContent = "x";
    const ly = el("text", { x: x0 + pitch * 0.08, y: y1 - pitch * 0.72, class: "axis-label", "font-size": fs }, svg);
    ly.textContent = "y";
    const cells = [];
    setup.sensors.forEach((s, i) => {
      const g = el("g", { class: "sensor", transform: "translate(" + pts[i][0].toFixed(2) + "," + pts[i][1].toFixed(2) + ")" }, svg);
      const h = pitch * 0.46;
      el("rect", { x: -h, y: -h, width: 2 * h, height: 2 * h, rx: pitch * 0.06, class: "sensor-cell" }, g);
      const lab = el("text", { x: -h + pitch * 0.05, y: -h + fs * 0.9, class: "sensor-label", "font-size": fs * 0.8 }, g);
      lab.textContent = s.label;
      const normal = el("circle", { cx: 0, cy: 0, r: 0, fill: "none", "stroke-width": pitch * 0.025 }, g);
      const normalMark = el("path", { d: "", "stroke-width": pitch * 0.025, fill: "none" }, g);
      const arrow = el("path", { d: "", "data-sensor": String(i), "stroke-width": pitch * 0.045, fill: "none",
        "stroke-linecap": "round", "stroke-linejoin": "round", class: "arrow" }, g);
      const tip = el("title", {}, arrow);
      const mark = el("text", { x: h - pitch * 0.05, y: -h + fs * 0.9, "text-anchor": "end", class: "mark", "font-size": fs * 0.85 }, g);
      cells.push({ g, normal, normalMark, arrow, tip, mark, label: s.label });
    });
    const mag = el("g", { id: "magnet-plan", visibility: "hidden" }, svg);
    el("circle", { cx: 0, cy: 0, r: pitch * 0.12, fill: "none", stroke: "#d62728", "stroke-width": pitch * 0.04 }, mag);
    el("path", { d: "", stroke: "#d62728", "stroke-width": pitch * 0.04, class: "axis" }, mag);
    geo = { pts, pitch, cells, mag, scale: 250 / Math.max(100, Math.hypot(x1 - x0, y1 - y0)) };
    view.sensors = setup.sensors.length;
    const lo = setup.field_range_T[0], hi = setup.field_range_T[1];
    $("legend").innerHTML = "";
    const a = document.createElement("span"); a.textContent = "|B| " + uT(lo); $("legend").appendChild(a);
    const r = document.createElement("span"); r.className = "ramp"; $("legend").appendChild(r);
    const b = document.createElement("span"); b.textContent = uT(hi) + (setup.full_scale_T ? " (full scale)" : ""); $("legend").appendChild(b);
  }

  function drawPlan(f) {
    const pl = setup.plane, P = geo.pitch, L = P * 0.44;
    f.sensors.forEach((s) => {
      const c = geo.cells[s.i];
      if (!c) return;
      c.g.setAttribute("class", "sensor " + s.state);
      c.mark.textContent = s.state === "saturated" ? "SAT" : s.state === "invalid" ? "✕" : "";
      if (!s.inplane_T) {
        c.arrow.setAttribute("d", ""); c.normal.setAttribute("r", 0); c.normalMark.setAttribute("d", "");
        c.tip.textContent = "sensor " + c.label + ": " + s.state;
        return;
      }
      const bi = Math.hypot(s.inplane_T[0], s.inplane_T[1]);
      const len = bi > 0 ? L * (0.12 + 0.88 * level(bi)) * (level(bi) > 0 ? 1 : 0) : 0;
      const ux = bi > 0 ? s.inplane_T[0] / bi : 0, uy = bi > 0 ? -s.inplane_T[1] / bi : 0;
      const x = ux * len, y = uy * len, hd = Math.min(P * 0.12, len * 0.45);
      const d = len > 0 ? "M0,0L" + x.toFixed(2) + "," + y.toFixed(2) +
        "M" + (x - hd * (ux - uy * 0.6)).toFixed(2) + "," + (y - hd * (uy + ux * 0.6)).toFixed(2) +
        "L" + x.toFixed(2) + "," + y.toFixed(2) +
        "L" + (x - hd * (ux + uy * 0.6)).toFixed(2) + "," + (y - hd * (uy - ux * 0.6)).toFixed(2) : "";
      c.arrow.setAttribute("d", d);
      c.arrow.setAttribute("stroke", s.color);
      const bn = s.normal_T, rn = P * 0.3 * level(Math.abs(bn));
      c.normal.setAttribute("r", rn.toFixed(2));
      c.normal.setAttribute("stroke", s.color);
      c.normalMark.setAttribute("stroke", s.color);
      const m = rn * 0.55;
      c.normalMark.setAttribute("d", rn <= 0 ? "" : bn > 0
        ? "M" + (-m * 0.3) + ",0a" + (m * 0.3) + "," + (m * 0.3) + " 0 1,0 " + (m * 0.6) + ",0a" + (m * 0.3) + "," + (m * 0.3) + " 0 1,0 " + (-m * 0.6) + ",0"
        : "M" + (-m) + "," + (-m) + "L" + m + "," + m + "M" + (-m) + "," + m + "L" + m + "," + (-m));
      c.tip.textContent = "sensor " + c.label + ": |B| " + uT(s.magnitude_T) + ", in plane " + uT(bi) +
        ", normal " + (bn >= 0 ? "+" : "−") + uT(Math.abs(bn)) + (s.state !== "ok" ? " (" + s.state + ")" : "");
    });
    const p = f.magnet || f.tracker;
    if (p) {
      const d = sub(p.position_m, pl.origin_m);
      const x = dot(d, pl.e1) * 1e3, y = -dot(d, pl.e2) * 1e3;
      const ux = dot(p.axis, pl.e1), uy = -dot(p.axis, pl.e2);
      geo.mag.setAttribute("transform", "translate(" + x.toFixed(2) + "," + y.toFixed(2) + ")");
      geo.mag.setAttribute("visibility", "visible");
      geo.mag.lastChild.setAttribute("d", "M0,0L" + (ux * P * 0.4).toFixed(2) + "," + (uy * P * 0.4).toFixed(2));
      geo.mag.firstChild.setAttribute("stroke", f.magnet ? "#d62728" : "#1f77b4");
    } else {
      geo.mag.setAttribute("visibility", "hidden");
    }
  }

  // ------------------------------------------------------------------ the workspace, 3-D
  function project(p) {  // p in mm (array frame, about the plane's origin) → [x, y] on the SVG
    const ca = Math.cos(cam.az), sa = Math.sin(cam.az), ce = Math.cos(cam.el), se = Math.sin(cam.el);
    const x1 = ca * p[0] - sa * p[1], y1 = sa * p[0] + ca * p[1];
    const up = p[2] * ce + y1 * se;
    const s = geo.scale * cam.zoom;
    return [x1 * s, -(up - 45 * ce) * s];
  }
  const rel = (p) => { const o = setup.plane.origin_m; return [(p[0] - o[0]) * 1e3, (p[1] - o[1]) * 1e3, (p[2] - o[2]) * 1e3]; };
  const xy = (q) => q[0].toFixed(2) + "," + q[1].toFixed(2);
  function line(g, a, b, attrs) {
    const A = project(a), B = project(b);
    return el("line", Object.assign({ x1: A[0].toFixed(2), y1: A[1].toFixed(2), x2: B[0].toFixed(2), y2: B[1].toFixed(2) }, attrs), g);
  }

  function drawSpace(f) {
    const svg = $("space");
    while (svg.firstChild) svg.removeChild(svg.firstChild);
    if (!setup) return;
    const P = geo.pitch, pts = setup.sensors.map((s) => rel(s.position_m));
    const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]), z = pts.reduce((a, p) => a + p[2], 0) / pts.length;
    const x0 = Math.min(...xs) - P * 0.6, x1 = Math.max(...xs) + P * 0.6, y0 = Math.min(...ys) - P * 0.6, y1 = Math.max(...ys) + P * 0.6;
    el("polygon", { points: [[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]].map((q) => xy(project(q))).join(" "), class: "plane" }, svg);
    // axes: x, y along the plane's edges, z up from its corner
    const o = [x0, y0, z];
    [[[x0 + 30, y0, z], "x"], [[x0, y0 + 30, z], "y"], [[x0, y0, z + 30], "z"]].forEach(([e, name]) => {
      line(svg, o, e, { class: "axis-line" });
      const q = project(e), t = el("text", { x: q[0].toFixed(1), y: q[1].toFixed(1), class: "axis-label" }, svg);
      t.textContent = name;
    });
    const sensors = f ? f.sensors : [];
    pts.forEach((p, i) => {
      const q = project(p), s = sensors[i];
      el("circle", { cx: q[0].toFixed(2), cy: q[1].toFixed(2), r: 1.6, fill: s && s.state !== "ok" ? "#d92d20" : "#98a2b3" }, svg);
      if (s && s.B_T && s.magnitude_T > 0) {
        const len = P * 0.42 * level(s.magnitude_T), u = s.B_T.map((b) => b / s.magnitude_T);
        line(svg, p, [p[0] + u[0] * len, p[1] + u[1] * len, p[2] + u[2] * len], { stroke: s.color, "stroke-width": 1.6, "stroke-linecap": "round" });
      }
    });
    // the trail, fading with age
    for (let i = 1; i < trail.length; i++) {
      line(svg, trail[i - 1], trail[i], { stroke: "#d62728", "stroke-width": 1.4, "stroke-opacity": (0.05 + 0.55 * i / trail.length).toFixed(3) });
    }
    const pose3 = (p) => p ? { c: rel(p.position_m), u: p.axis } : null;
    const est = f ? pose3(f.magnet) : null, trk = f ? pose3(f.tracker) : null;
    if (est && trk) line(svg, est.c, trk.c, { stroke: "#344054", "stroke-width": 1, "stroke-dasharray": "3 2" });
    if (trk) magnet(svg, trk, "#1f77b4", true, null);
    const g = magnet(svg, est || { c: [0, 0, 0], u: [0, 0, 1] }, "#d62728", false, "magnet");
    if (!est) g.setAttribute("visibility", "hidden");
  }

  function magnet(svg, p, color, hollow, id) {
    const g = el("g", id ? { id } : {}, svg);
    if (id) g.setAttribute("data-position", p.c.map((v) => v.toFixed(2)).join(" "));
    const foot = [p.c[0], p.c[1], setup ? rel(setup.plane.origin_m)[2] : 0];
    line(g, p.c, foot, { stroke: color, "stroke-width": 0.7, "stroke-dasharray": "1 2", "stroke-opacity": 0.7 });
    const h = 14, a = [p.c[0] - p.u[0] * h, p.c[1] - p.u[1] * h, p.c[2] - p.u[2] * h], b = [p.c[0] + p.u[0] * h, p.c[1] + p.u[1] * h, p.c[2] + p.u[2] * h];
    line(g, a, p.c, { stroke: hollow ? color : "#1f3a93", "stroke-width": 4, "stroke-linecap": "round", "stroke-dasharray": hollow ? "2 1.5" : "" });
    line(g, p.c, b, { stroke: color, "stroke-width": 4, "stroke-linecap": "round", "stroke-dasharray": hollow ? "2 1.5" : "" });
    const q = project(p.c);
    el("circle", { cx: q[0].toFixed(2), cy: q[1].toFixed(2), r: 3.2, fill: hollow ? "#fff" : color, stroke: color, "stroke-width": 1.2 }, g);
    const n = project(b);
    const t = el("text", { x: (n[0] + 2).toFixed(1), y: (n[1] - 2).toFixed(1), "font-size": 7, fill: color }, g);
    t.textContent = "N";
    return g;
  }

  // turning and zooming the 3-D view
  (function controls() {
    const svg = $("space");
    let drag = null;
    svg.addEventListener("pointerdown", (e) => { drag = { x: e.clientX, y: e.clientY, az: cam.az, el: cam.el }; svg.setPointerCapture(e.pointerId); });
    svg.addEventListener("pointermove", (e) => {
      if (!drag) return;
      cam.az = drag.az - (e.clientX - drag.x) * 0.01;
      cam.el = Math.max(0, Math.min(Math.PI / 2, drag.el + (e.clientY - drag.y) * 0.01));
      drawSpace(view.lastFrame);
    });
    svg.addEventListener("pointerup", () => { drag = null; });
    svg.addEventListener("wheel", (e) => { e.preventDefault(); cam.zoom = Math.max(0.3, Math.min(5, cam.zoom * Math.exp(-e.deltaY * 0.001))); drawSpace(view.lastFrame); }, { passive: false });
    svg.addEventListener("dblclick", () => { cam.az = -0.65; cam.el = 0.95; cam.zoom = 1; drawSpace(view.lastFrame); });
  })();

  // ------------------------------------------------------------------ the numbers
  function showFrame(f) {
    const n = f.n_frames ? " of " + f.n_frames : "";
    text("frame", (f.config !== undefined ? "configuration " + f.config : "frame " + (f.k + 1)) + n +
      (f.t_s !== null && f.t_s !== undefined ? ", t " + f.t_s.toFixed(2) + " s" : ""));
    if (f.quality) text("verdict", f.quality.ok ? "good" : "cannot be trusted: " + f.quality.reasons.join(", "), f.quality.ok ? "good" : "bad");
    else text("verdict", f.config !== undefined ? "burst recorded (not localized while collecting)" : "—", "");
    text("latency", f.latency_s === null || f.latency_s === undefined ? "—" : (f.latency_s * 1e3).toFixed(2) + " ms" +
      (f.rate_hz ? ", " + f.rate_hz.toFixed(0) + " frames/s" : ""));
    text("estimate", f.magnet ? pos(f.magnet.position_m) + " " + ax(f.magnet.axis) + (f.filtered ? " (filtered)" : "") : "—");
    text("tracker", f.tracker ? pos(f.tracker.position_m) + " " + ax(f.tracker.axis) : "none");
    text("error", f.error ? mm(f.error.position_m) + " mm, " + f.error.axis_deg.toFixed(2) + "°" : "—");
    const counts = {};
    f.sensors.forEach((s) => { counts[s.state] = (counts[s.state] || 0) + 1; });
    text("sensor-states", Object.keys(counts).map((k) => counts[k] + " " + k).join(", ") +
      (f.background_subtracted === false ? " (background not subtracted)" : ""));
  }

  function showProgress(p) {
    $("collection").hidden = false;
    const frac = p.n_configs ? p.done / p.n_configs : 0;
    $("collect-bar").style.width = (100 * frac).toFixed(1) + "%";
    text("collect-config", p.state === "collecting" ? p.config + " of " + p.n_configs + " (" + p.done + " done)" : p.done + " of " + p.n_configs + " done");
    text("collect-retakes", String(p.retakes));
    text("collect-saturated", String(p.saturated));
    text("collect-lost", String(p.frames_lost));
    text("collect-left", p.state === "collecting" ? fmtTime(p.time_left_s) : "—");
    setState(p.state, p.stopped);
  }

  function setState(state, reason) {
    view.state = state;
    const label = state === "stopped" ? "stopped" + (reason ? ": " + reason : "") : state === "done" ? "done" : state || "—";
    text("state", label, "badge " + (state === "done" ? "done" : state === "stopped" ? "stopped" : "on"));
  }

  function handle(m) {
    view.messages++;
    if (m.type === "setup") {
      setup = m; view.setup = m; trail = [];
      text("source", m.source + (m.method ? " · " + m.method : ""));
      document.title = "calib view · " + m.source;
      buildPlan();
      drawSpace(null);
      setState(m.kind === "collect" ? "collecting" : "running");
    } else if (m.type === "frame" && setup) {
      view.framesReceived++;
      view.lastFrameTime = Date.now();
      view.lastStreamTime = m.t_s;
      view.lastFrame = m;
      if (m.magnet) {
        trail.push(rel(m.magnet.position_m));
        if (trail.length > TRAIL) trail.shift();
      }
      drawPlan(m);
      drawSpace(m);
      showFrame(m);
      text("received", String(view.framesReceived));
      if (ws && ws.readyState === WebSocket.OPEN) ws.send("ack");  // drawn: the server may send the next
    } else if (m.type === "progress") {
      view.progress = m;
      showProgress(m);
    } else if (m.type === "stats") {
      view.dropped = m.dropped;
      text("dropped", String(m.dropped));
    } else if (m.type === "end") {
      view.ended = m;
      setState(m.state, m.reason);
    }
  }

  // ------------------------------------------------------------------ the connection
  function connect() {
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws" +
      (token ? "?token=" + encodeURIComponent(token) : "");
    ws = new WebSocket(url);
    ws.onopen = () => { view.connected = true; retry = 500; text("connection", "live", "badge on"); };
    ws.onmessage = (e) => { try { handle(JSON.parse(e.data)); } catch (x) { console.warn("calib view: a message could not be shown", x); } };
    ws.onclose = () => {
      view.connected = false;
      text("connection", view.ended ? "server closed" : "reconnecting…", "badge off");
      setTimeout(connect, retry);
      retry = Math.min(retry * 2, 5000);
    };
  }
  connect();
})();
