/* semvps viewer: plain JS, no dependencies, no network beyond this server. */
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const state = { info: null, map: null, result: null, view: null, prior: null, estimate: null, candidates: null, session: null };

  // --- the one colour map of likelihood (viridis control points, linearly interpolated) ------
  // The map's squares, the heatmap and both legends use it, scaled to the same [lo, hi].
  const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  const LIKELIHOOD = VIRIDIS;
  function legend(el, lo, hi, note) {
    el.style.backgroundImage = gradientCss(LIKELIHOOD);
    el.innerHTML = `<span>${lo.toFixed(3)}</span><span>${note}</span><span>${hi.toFixed(3)}</span>`;
    el.hidden = false;
  }
  function cmap(stops, t) {
    if (!Number.isFinite(t)) return "rgb(255,255,255)";
    t = Math.min(1, Math.max(0, t));
    const x = t * (stops.length - 1), i = Math.min(stops.length - 2, Math.floor(x)), f = x - i;
    const c = stops[i].map((v, k) => Math.round(v + f * (stops[i + 1][k] - v)));
    return `rgb(${c[0]},${c[1]},${c[2]})`;
  }
  function gradientCss(stops) {
    return "linear-gradient(to right," + stops.map((c, i) => `rgb(${c}) ${(100 * i) / (stops.length - 1)}%`).join(",") + ")";
  }

  // --- HTTP --------------------------------------------------------------------------------
  function headers() {
    const k = $("apikey").value;
    return k ? { "X-API-Key": k } : {};
  }
  async function getJSON(url) {
    const r = await fetch(url, { headers: headers() });
    const body = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(body.message || `${url}: HTTP ${r.status}`);
    return body;
  }

  // --- geo: affine local <-> lon/lat from /v1/map --------------------------------------------
  function lonlatFromLocal(x, y) {
    const [a, b] = state.map.lonlat_from_local;
    return { lon: a[0] * x + a[1] * y + a[2], lat: b[0] * x + b[1] * y + b[2] };
  }
  function localFromLonlat(lon, lat) {
    const [a, b] = state.map.local_from_lonlat;
    return { x: a[0] * lon + a[1] * lat + a[2], y: b[0] * lon + b[1] * lat + b[2] };
  }

  // --- map ---------------------------------------------------------------------------------
  const canvas = $("map"), ctx = canvas.getContext("2d");
  function fitView(x0, y0, x1, y1) {
    const w = canvas.width, h = canvas.height, pad = 12;
    const s = Math.min((w - 2 * pad) / Math.max(1e-6, x1 - x0), (h - 2 * pad) / Math.max(1e-6, y1 - y0));
    state.view = { cx: (x0 + x1) / 2, cy: (y0 + y1) / 2, s };
  }
  function toPx(x, y) {
    const v = state.view;
    return [canvas.width / 2 + (x - v.cx) * v.s, canvas.height / 2 - (y - v.cy) * v.s];
  }
  function fromPx(px, py) {
    const v = state.view;
    return [v.cx + (px - canvas.width / 2) / v.s, v.cy - (py - canvas.height / 2) / v.s];
  }
  function arrow(x, y, yawDeg, len, color) {
    const r = (yawDeg * Math.PI) / 180, [px, py] = toPx(x, y);
    const ex = px + Math.sin(r) * len, ey = py - Math.cos(r) * len;
    ctx.strokeStyle = color; ctx.fillStyle = color; ctx.lineWidth = 2.5;
    ctx.beginPath(); ctx.moveTo(px, py); ctx.lineTo(ex, ey); ctx.stroke();
    const a = Math.atan2(ey - py, ex - px);
    ctx.beginPath(); ctx.moveTo(ex, ey);
    ctx.lineTo(ex - 9 * Math.cos(a - 0.45), ey - 9 * Math.sin(a - 0.45));
    ctx.lineTo(ex - 9 * Math.cos(a + 0.45), ey - 9 * Math.sin(a + 0.45));
    ctx.closePath(); ctx.fill();
  }
  function marker(x, y, color, shape) {
    const [px, py] = toPx(x, y);
    ctx.fillStyle = color; ctx.strokeStyle = "#000"; ctx.lineWidth = 1.2;
    ctx.beginPath();
    if (shape === "x") {
      ctx.save(); ctx.translate(px, py); ctx.rotate(Math.PI / 4);
      ctx.rect(-7, -2.5, 14, 5); ctx.rect(-2.5, -7, 5, 14); ctx.restore();
    } else {
      ctx.arc(px, py, 6, 0, 2 * Math.PI);
    }
    ctx.fill(); ctx.stroke();
  }
  function drawMap() {
    if (!state.map || !state.view) return;
    const m = state.map;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.fillStyle = "#fbfcfd"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    const [[bx0, by0], [bx1, by1]] = m.bounds_local;
    let [p0x, p0y] = toPx(bx0, by1), [p1x, p1y] = toPx(bx1, by0);
    ctx.fillStyle = "#eef2ea"; ctx.fillRect(p0x, p0y, p1x - p0x, p1y - p0y);
    ctx.strokeStyle = "#9aa6b2"; ctx.setLineDash([4, 3]); ctx.strokeRect(p0x, p0y, p1x - p0x, p1y - p0y); ctx.setLineDash([]);
    ctx.fillStyle = "#a9adb3"; ctx.strokeStyle = "#a9adb3"; ctx.lineWidth = 0.5;
    ctx.beginPath();
    for (const t of m.triangles) {
      const a = toPx(t[0], t[1]), b = toPx(t[2], t[3]), c = toPx(t[4], t[5]);
      ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.lineTo(c[0], c[1]); ctx.closePath();
    }
    ctx.fill(); ctx.stroke();
    const c = state.candidates;
    if (c && c.positions_local.length) {
      const vals = c.values, lo = Math.min(...vals), hi = Math.max(...vals);
      const half = Math.max(2, (state.result ? state.result.heatmap.spacing_m : 1) * state.view.s * 0.45);
      c.positions_local.forEach((p, i) => {
        const [px, py] = toPx(p[0], p[1]);
        ctx.fillStyle = cmap(LIKELIHOOD, hi > lo ? (vals[i] - lo) / (hi - lo) : 1);
        ctx.fillRect(px - half, py - half, 2 * half, 2 * half);
      });
      if (state.prior && c.radius_m) {
        const [px, py] = toPx(state.prior.x, state.prior.y);
        ctx.strokeStyle = "#d7191c"; ctx.setLineDash([5, 4]); ctx.lineWidth = 1.2;
        ctx.beginPath(); ctx.arc(px, py, c.radius_m * state.view.s, 0, 2 * Math.PI); ctx.stroke(); ctx.setLineDash([]);
      }
    }
    drawSession();
    const L = 34;
    if (state.prior) {
      if (Number.isFinite(state.prior.yaw)) arrow(state.prior.x, state.prior.y, state.prior.yaw, L, "#d7191c");
      marker(state.prior.x, state.prior.y, "#d7191c", "o");
    }
    if (state.estimate) { arrow(state.estimate.x, state.estimate.y, state.estimate.yaw, L, "#2b83ba"); marker(state.estimate.x, state.estimate.y, "#2b83ba", "x"); }
    scaleBar();
  }
  function scaleBar() {
    const target = 100 / state.view.s;
    const pow = Math.pow(10, Math.floor(Math.log10(target)));
    const len = [1, 2, 5, 10].map((k) => k * pow).filter((v) => v <= target).pop() || pow;
    const px = len * state.view.s, x = 14, y = canvas.height - 16;
    ctx.fillStyle = "rgba(255,255,255,0.85)"; ctx.fillRect(x - 6, y - 18, px + 52, 26);
    ctx.strokeStyle = "#222"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(x + px, y); ctx.moveTo(x, y - 5); ctx.lineTo(x, y + 3); ctx.moveTo(x + px, y - 5); ctx.lineTo(x + px, y + 3); ctx.stroke();
    ctx.fillStyle = "#222"; ctx.font = "12px sans-serif"; ctx.fillText(`${len} m`, x + px + 6, y + 4);
    ctx.fillText("N ↑", canvas.width - 34, 20);
  }

  let drag = null;
  canvas.addEventListener("mousedown", (e) => { drag = { x: e.offsetX, y: e.offsetY, moved: false }; });
  canvas.addEventListener("mousemove", (e) => {
    if (!drag || !state.view) return;
    const dx = e.offsetX - drag.x, dy = e.offsetY - drag.y;
    if (Math.abs(dx) + Math.abs(dy) > 3) drag.moved = true;
    if (drag.moved) {
      state.view.cx -= dx / state.view.s; state.view.cy += dy / state.view.s;
      drag.x = e.offsetX; drag.y = e.offsetY; drawMap();
    }
  });
  canvas.addEventListener("mouseup", (e) => {
    if (drag && !drag.moved && state.map && state.map.lonlat_from_local) {
      const [x, y] = fromPx(e.offsetX, e.offsetY), ll = lonlatFromLocal(x, y);
      $("lat").value = ll.lat.toFixed(7); $("lon").value = ll.lon.toFixed(7);
      updatePriorFromForm();
    }
    drag = null;
  });
  canvas.addEventListener("wheel", (e) => {
    if (!state.view) return;
    e.preventDefault();
    const [x, y] = fromPx(e.offsetX, e.offsetY), k = e.deltaY < 0 ? 1.25 : 0.8;
    state.view.s *= k;
    state.view.cx = x - (x - state.view.cx) / k; state.view.cy = y - (y - state.view.cy) / k;
    drawMap();
  }, { passive: false });

  function updatePriorFromForm() {
    const lat = parseFloat($("lat").value), lon = parseFloat($("lon").value), yaw = parseFloat($("heading").value);
    if (state.map && state.map.local_from_lonlat && Number.isFinite(lat) && Number.isFinite(lon)) {
      const p = localFromLonlat(lon, lat);
      state.prior = { x: p.x, y: p.y, yaw };
    }
    drawMap();
  }
  ["lat", "lon", "heading"].forEach((id) => $(id).addEventListener("change", updatePriorFromForm));

  // --- heatmap -----------------------------------------------------------------------------
  function drawHeatmap(hm) {
    const cv = $("heatmap"), g = cv.getContext("2d");
    g.clearRect(0, 0, cv.width, cv.height);
    const ij = hm.grid_ij, vals = hm.values;
    if (!ij.length) return;
    const n = Math.max(1, ...ij.map((p) => Math.max(Math.abs(p[0]), Math.abs(p[1]))));
    const cells = 2 * n + 1, cs = Math.floor((cv.width - 20) / cells), off = (cv.width - cs * cells) / 2;
    const lo = Math.min(...vals), hi = Math.max(...vals);
    g.fillStyle = "#fff"; g.fillRect(0, 0, cv.width, cv.height);
    g.strokeStyle = "#e3e6ec"; g.strokeRect(off, off, cs * cells, cs * cells);
    ij.forEach((p, k) => {
      g.fillStyle = cmap(LIKELIHOOD, hi > lo ? (vals[k] - lo) / (hi - lo) : 1);
      g.fillRect(off + (p[0] + n) * cs, off + (n - p[1]) * cs, cs, cs);
    });
    const center = (i, j) => [off + (i + n + 0.5) * cs, off + (n - j + 0.5) * cs];
    const [bx, by] = center(ij[hm.best_index][0], ij[hm.best_index][1]);
    g.strokeStyle = "#00e5ff"; g.lineWidth = 3;
    g.beginPath(); g.moveTo(bx - 6, by - 6); g.lineTo(bx + 6, by + 6); g.moveTo(bx + 6, by - 6); g.lineTo(bx - 6, by + 6); g.stroke();
    const [qx, qy] = center(0, 0);
    g.fillStyle = "#d7191c"; g.strokeStyle = "#000"; g.lineWidth = 1;
    g.beginPath(); g.arc(qx, qy, 4, 0, 2 * Math.PI); g.fill(); g.stroke();
    legend($("heat-legend"), lo, hi, `likelihood · cell ${hm.spacing_m} m · red: prior · cyan: best`);
  }

  // --- result table ----------------------------------------------------------------------------
  // a GeoPose response is the protocol's objects plus ours under "semvps": the viewer reads ours (with the geopose)
  function ours(answer) { return { ...answer.semvps, geopose: answer.geopose }; }
  function fmt(v, d) { return v === null || v === undefined ? "—" : Number(v).toFixed(d); }
  function showResult(r) {
    const p = r.pose, q = r.geopose ? r.geopose.quaternion : null, a = r.accuracy, t = r.timing_s;
    const rows = [
      ["status", `<span class="badge ${r.status}">${r.status}</span> ${r.reason || ""}`],
      ["lat, lon", `${fmt(p.lat, 7)}, ${fmt(p.lon, 7)}`],
      ["h", `${fmt(p.h, 2)} m`],
      ["yaw / pitch / roll", `${fmt(p.yaw_true_deg ?? p.yaw_deg, 1)}° (true N) / ${fmt(p.pitch_deg, 1)}° / ${fmt(p.roll_deg, 1)}°`],
      ["quaternion x y z w", q ? [q.x, q.y, q.z, q.w].map((v) => v.toFixed(4)).join(" ") : "—"],
      ["accuracy (68 %)", `${fmt(a.horizontal_m, 2)} m, yaw ${fmt(a.yaw_deg, 1)}°${a.bounded_by_search ? " (bounded by the search)" : ""}`],
      ["scores", `dice ${fmt(r.scores.dice, 3)} · jaccard ${fmt(r.scores.jaccard, 3)} · BF ${fmt(r.scores.bf, 3)} · L ${fmt(r.scores.likelihood, 4)}`],
      ["disagreement", `${fmt(100 * r.disagreement, 1)} % of pixels`],
      ["search", `${r.candidates_evaluated} candidates at ${r.positions_evaluated} positions (${r.preset})`],
      ["time", `${fmt(t.total_s, 2)} s (localize ${fmt(t.localize_s, 2)} s)`],
    ];
    if (r.warnings && r.warnings.length) rows.push(["warnings", r.warnings.join("<br>")]);
    $("result").tBodies[0].innerHTML = rows.map(([k, v]) => `<tr><th>${k}</th><td>${v}</td></tr>`).join("");
    $("result").dataset.status = r.status;
  }

  // an error replaces the previous result: no stale images, heatmap, estimate or table
  function clearResult() {
    state.result = null; state.candidates = null; state.estimate = null;
    $("result").tBodies[0].innerHTML = ""; delete $("result").dataset.status;
    for (const id of ["img-query", "img-candidate", "img-disagreement"]) { const im = $(id); im.hidden = true; im.removeAttribute("src"); }
    const cv = $("heatmap"); cv.getContext("2d").clearRect(0, 0, cv.width, cv.height);
    $("heat-legend").hidden = true; $("map-legend").hidden = true;
    sessionLegend();
    drawMap();
  }
  function showImage(id, src) { const im = $(id); im.src = src; im.hidden = false; }

  function setStatus(text, cls) {
    const s = $("status");
    s.textContent = text; s.className = cls || "";
  }

  // --- submit ----------------------------------------------------------------------------------
  $("query-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const file = $("image").files[0];
    if (!file) { setStatus("Pick a label image first.", "error"); return; }
    const fd = new FormData();
    fd.append("image", file, file.name);
    const add = (name, id) => { const v = $(id).value.trim(); if (v !== "") fd.append(name, v); };
    add("lat", "lat"); add("lon", "lon"); add("heading_deg", "heading");  // empty heading: compass-free
    add("pitch_deg", "pitch"); add("roll_deg", "roll");
    add("accuracy_m", "accuracy"); add("fov_deg", "fov"); add("preset", "preset"); add("palette", "palette");
    fd.append("visualize", "true");
    if (/\.jpe?g$/i.test(file.name)) fd.append("image_format", "JPG");
    $("submit").disabled = true; document.body.dataset.state = "busy";
    setStatus("Localizing…");
    try {
      const r = await fetch("/v1/localize/upload", { method: "POST", body: fd, headers: headers() });
      const answer = await r.json().catch(() => ({ message: `HTTP ${r.status}` }));
      if (!r.ok) throw new Error(`${r.status} ${answer.error || ""}: ${answer.message || ""}`);
      const body = ours(answer);
      const res = await getJSON(body.result_url);
      state.result = res;
      showImage("img-query", res.images.query);
      showImage("img-candidate", res.images.candidate);
      showImage("img-disagreement", res.images.disagreement);
      drawHeatmap(res.heatmap);
      state.candidates = res.candidates;
      const v = res.candidates.values;
      if (v.length) legend($("map-legend"), Math.min(...v), Math.max(...v), "likelihood of each searched position");
      state.prior = { x: body.prior.position_local[0], y: body.prior.position_local[1], yaw: body.prior.yaw_deg };
      state.estimate = { x: body.pose.position_local[0], y: body.pose.position_local[1], yaw: body.pose.yaw_deg };
      const z = Math.max(12, 3 * res.candidates.radius_m);
      fitView(state.prior.x - z, state.prior.y - z, state.prior.x + z, state.prior.y + z);
      drawMap();
      showResult(body);
      setStatus(`${body.status}: ${fmt(body.pose.lat, 6)}, ${fmt(body.pose.lon, 6)}, yaw ${fmt(body.pose.yaw_true_deg ?? body.pose.yaw_deg, 1)}° in ${fmt(body.timing_s.total_s, 2)} s`, body.status);
      document.body.dataset.state = "done";
    } catch (err) {
      clearResult();
      setStatus(String(err.message || err), "error");
      document.body.dataset.state = "error";
    } finally {
      $("submit").disabled = false;
    }
  });

  // --- sessions: a walk, frame by frame ----------------------------------------------------------
  // state.session = { id, ended, frames: [{ n, name, t_s, status, error, gnss, filtered, likelihood, ... }],
  //                   smoothed: [{x, y, yaw}] | null }. Frames go to POST /v1/sessions/{id}/frames as
  // OSCP GeoPose JSON with the prior fields of the query form; GET /v1/sessions/{id} gives the smoothed track.
  const SESSION_COLOR = { gnss: "#d7191c", filtered: "#2b83ba", smoothed: "#542788" };
  function sessionPoints() {
    const s = state.session;
    if (!s) return [];
    const pts = [];
    for (const f of s.frames) { if (f.gnss) pts.push(f.gnss); if (f.filtered) pts.push(f.filtered); }
    for (const p of s.smoothed || []) if (p) pts.push(p);
    return pts;
  }
  function likelihoodRange() {
    const v = state.session ? state.session.frames.filter((f) => f.filtered && Number.isFinite(f.likelihood)).map((f) => f.likelihood) : [];
    return v.length ? [Math.min(...v), Math.max(...v)] : null;
  }
  function sessionLegend() {
    const r = likelihoodRange();
    if (state.candidates || !r) return;
    legend($("map-legend"), r[0], r[1], "likelihood of each session frame's answer");
  }
  function drawSession() {
    const s = state.session;
    if (!s || !state.view) return;
    const sc = state.view.s, r = likelihoodRange();
    const line = (pts, color, width, dash) => {
      const q = pts.filter(Boolean);
      if (q.length < 2) return;
      ctx.strokeStyle = color; ctx.lineWidth = width; ctx.setLineDash(dash || []);
      ctx.beginPath();
      q.forEach((p, i) => { const [px, py] = toPx(p.x, p.y); if (i) ctx.lineTo(px, py); else ctx.moveTo(px, py); });
      ctx.stroke(); ctx.setLineDash([]);
    };
    // the 68 % circles first, then the lines, then the points on top
    for (const f of s.frames) {
      if (!f.filtered || !Number.isFinite(f.filtered.acc)) continue;
      const [px, py] = toPx(f.filtered.x, f.filtered.y);
      ctx.fillStyle = "rgba(43,131,186,0.10)"; ctx.strokeStyle = "rgba(43,131,186,0.7)"; ctx.lineWidth = 1;
      ctx.beginPath(); ctx.arc(px, py, Math.max(2, f.filtered.acc * sc), 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
    }
    line(s.frames.map((f) => f.gnss), SESSION_COLOR.gnss, 1, [3, 3]);
    line(s.frames.map((f) => f.filtered), SESSION_COLOR.filtered, 1.5);
    line(s.smoothed || [], SESSION_COLOR.smoothed, 2.5);
    for (const p of s.smoothed || []) {
      if (!p) continue;
      const [px, py] = toPx(p.x, p.y);
      ctx.fillStyle = SESSION_COLOR.smoothed; ctx.beginPath(); ctx.arc(px, py, 2.5, 0, 2 * Math.PI); ctx.fill();
    }
    for (const f of s.frames) {
      if (f.gnss) {
        const [px, py] = toPx(f.gnss.x, f.gnss.y);
        ctx.fillStyle = SESSION_COLOR.gnss; ctx.strokeStyle = "#000"; ctx.lineWidth = 1;
        ctx.beginPath(); ctx.arc(px, py, 4, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
      }
      if (f.filtered) {
        arrow(f.filtered.x, f.filtered.y, f.filtered.yaw, 24, SESSION_COLOR.filtered);
        const [px, py] = toPx(f.filtered.x, f.filtered.y);
        const t = r && r[1] > r[0] ? (f.likelihood - r[0]) / (r[1] - r[0]) : 1;
        ctx.fillStyle = cmap(LIKELIHOOD, t); ctx.strokeStyle = "#000"; ctx.lineWidth = 1.2;
        ctx.beginPath(); ctx.arc(px, py, 6, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
      }
    }
  }
  // keep every session point in view (refit only when one falls outside)
  function followSession() {
    const pts = sessionPoints();
    if (!pts.length || !state.view) return;
    const m = 20, inside = pts.every((p) => { const [px, py] = toPx(p.x, p.y); return px > m && py > m && px < canvas.width - m && py < canvas.height - m; });
    if (inside && state.view.s > 2) return;
    const xs = pts.map((p) => p.x), ys = pts.map((p) => p.y);
    const cx = (Math.min(...xs) + Math.max(...xs)) / 2, cy = (Math.min(...ys) + Math.max(...ys)) / 2;
    const half = Math.max(12, (Math.max(...xs) - Math.min(...xs)) / 2 + 6, (Math.max(...ys) - Math.min(...ys)) / 2 + 6);
    fitView(cx - half, cy - half, cx + half, cy + half);
  }

  function setSessionStatus(text, cls) { const el = $("session-status"); el.textContent = text; el.className = cls || ""; }
  function sessionButtons(busy) {
    const live = !!(state.session && state.session.id && !state.session.ended);
    $("session-start").disabled = busy; $("session-end").disabled = busy || !live;
    $("frame-submit").disabled = busy || !live; $("session-smooth").disabled = busy || !live;
    $("session-form").dataset.state = busy ? "busy" : live ? "ready" : (state.session ? "ended" : "none");
  }
  function clearSessionResult() { $("session-result").tBodies[0].innerHTML = ""; delete $("session-result").dataset.status; }
  function listFrames() {
    const s = state.session;
    $("session-frames").innerHTML = s ? s.frames.map((f) => {
      const p = f.filtered, acc = p ? ` · ±${fmt(p.acc, 1)} m` : "", sm = f.smoothed ? " · smoothed" : "";
      const what = f.status === "error" ? f.error : f.status === "pending" ? "sending…"
        : `${p ? `${fmt(p.lat, 6)}, ${fmt(p.lon, 6)}, ${fmt(p.yaw_true, 1)}°` : "no filtered pose"}${acc} · L ${fmt(f.likelihood, 3)} · prior: ${f.prior_from}${sm}`;
      const data = p ? ` data-x="${p.x}" data-y="${p.y}"` : "";
      return `<li class="${f.status}" data-status="${f.status}" data-t="${f.t_s}"${data}><span class="badge ${f.status}">${f.status}</span> ` +
        `t ${fmt(f.t_s, 2)} s · ${escapeHtml(f.name)} — ${escapeHtml(what)}</li>`;
    }).join("") : "";
  }
  function escapeHtml(s) { return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]); }
  function showFrameResult(b, f) {
    const a = b.accuracy, p = b.filtered;
    const rows = [
      ["frame", `#${f.n + 1} of session (${b.session.frames} accepted) · t ${fmt(b.t_s, 2)} s`],
      ["status", `<span class="badge ${b.status}">${b.status}</span> ${escapeHtml(b.reason || "")}`],
      ["filtered", p ? `${fmt(p.lat, 7)}, ${fmt(p.lon, 7)} · yaw ${fmt(f.filtered.yaw_true, 1)}° · ±${fmt(p.horizontal_accuracy_m, 2)} m (${p.source})` : "—"],
      ["this frame", `${fmt(b.pose.lat, 7)}, ${fmt(b.pose.lon, 7)} · ±${fmt(a.horizontal_m, 2)} m, yaw ±${fmt(a.yaw_deg, 1)}°`],
      ["prior", `${b.prior_from}${b.prior.position_source && b.prior.position_source !== "gnss" ? ` (${b.prior.position_source})` : ""}`],
      ["scores", `dice ${fmt(b.scores.dice, 3)} · L ${fmt(b.scores.likelihood, 4)}`],
      ["time", `${fmt(b.timing_s.total_s, 2)} s`],
    ];
    if (b.warnings && b.warnings.length) rows.push(["warnings", b.warnings.map(escapeHtml).join("<br>")]);
    $("session-result").tBodies[0].innerHTML = rows.map(([k, v]) => `<tr><th>${k}</th><td>${v}</td></tr>`).join("");
    $("session-result").dataset.status = b.status;
  }
  async function sessionFetch(url, opts) {
    const r = await fetch(url, { ...opts, headers: { ...headers(), ...(opts && opts.body ? { "Content-Type": "application/json" } : {}) } });
    if (r.status === 204) return null;
    const body = await r.json().catch(() => ({ message: `HTTP ${r.status}` }));
    if (!r.ok) throw new Error(`${r.status} ${body.error || ""}: ${body.message || ""}`);
    return body;
  }
  async function fileBase64(file) {
    const buf = new Uint8Array(await file.arrayBuffer());
    let s = "";
    for (let i = 0; i < buf.length; i += 0x8000) s += String.fromCharCode.apply(null, buf.subarray(i, i + 0x8000));
    return btoa(s);
  }
  function num(id) { const v = $(id).value.trim(); return v === "" ? null : Number(v); }
  function frameBody(b64, file, t_s, n) {
    const heading = num("heading"), fov = num("fov"), lat = num("lat"), lon = num("lon");
    const cam = { sensorId: "camera", imageFormat: /\.jpe?g$/i.test(file.name) ? "JPG" : "PNG", imageBytes: b64 };
    if (fov !== null) cam.params = { fov_deg: fov };
    const body = {
      id: `viewer-${state.session.id}-${n}`, timestamp: Date.now(), type: "geopose",
      sensors: [{ id: "camera", type: "camera" }, { id: "gnss", type: "geolocation" }, { id: "imu", type: "orientation" }],
      sensorReadings: {
        cameraReadings: [cam],
        geolocationReadings: [{ sensorId: "gnss", latitude: lat, longitude: lon, accuracy: num("accuracy") }],
        orientationReadings: heading === null ? [] : [{ sensorId: "imu", yaw: heading, pitch: num("pitch") ?? 0, roll: num("roll") ?? 0 }],
      },
      palette: $("palette").value, t_s,
    };
    if ($("preset").value) body.preset = $("preset").value;
    return body;
  }
  function gnssLocal() {
    const lat = num("lat"), lon = num("lon");
    if (!state.map || !state.map.local_from_lonlat || lat === null || lon === null) return null;
    const p = localFromLonlat(lon, lat);
    return { x: p.x, y: p.y, acc: num("accuracy") };
  }
  function trackPose(p) {
    if (!p) return null;
    const conv = state.lastConvergence || 0;
    return { x: p.position_local[0], y: p.position_local[1], yaw: p.yaw_deg, yaw_true: p.yaw_deg - conv, lat: p.lat, lon: p.lon,
             acc: p.horizontal_accuracy_m, status: p.status };
  }
  function redraw() { followSession(); sessionLegend(); listFrames(); drawMap(); }

  async function startSession() {
    sessionButtons(true);
    const old = state.session;
    if (old && old.id && !old.ended) sessionFetch(`/v1/sessions/${old.id}`, { method: "DELETE" }).catch(() => {});
    state.session = null; clearSessionResult(); $("session-id").textContent = "no session";
    try {
      const preset = $("preset").value;
      const info = await sessionFetch("/v1/sessions", { method: "POST", body: JSON.stringify(preset ? { preset } : {}) });
      state.session = { id: info.id, info, ended: false, frames: [], smoothed: null };
      $("session-id").textContent = `session ${info.id} · expires ${new Date(info.expires).toLocaleTimeString()} (${info.ttl_s} s after the last frame)`;
      $("session-id").dataset.id = info.id;
      setSessionStatus("Session started: choose frame images and send them.", "ok");
    } catch (err) {
      delete $("session-id").dataset.id;
      setSessionStatus(String(err.message || err), "error");
    } finally {
      redraw(); sessionButtons(false);
    }
  }
  async function fetchSmoothed() {
    const s = state.session;
    const t = await sessionFetch(`/v1/sessions/${s.id}`);
    s.smoothed = t.frames.map((r) => trackPose(r.smoothed));
    // the server's track lists the frames it accepted, in order: the ones not refused
    const accepted = s.frames.filter((f) => f.status !== "error" && f.status !== "pending");
    accepted.forEach((f, i) => { f.smoothed = s.smoothed[i] || null; });
  }
  async function sendFrames(e) {
    e.preventDefault();
    const s = state.session, files = Array.from($("frame-image").files);
    if (!s || !s.id || s.ended) { setSessionStatus("Start a session first.", "error"); return; }
    if (!files.length) { setSessionStatus("Choose one or more frame images first.", "error"); return; }
    sessionButtons(true);
    let t_s = num("frame-t") ?? 0;
    const dt = num("frame-dt") ?? 1;
    try {
      for (const file of files) {
        const f = { n: s.frames.length, name: file.name, t_s, status: "pending", gnss: gnssLocal(), filtered: null, smoothed: null };
        s.frames.push(f); redraw();
        setSessionStatus(`Frame ${f.n + 1} (t ${t_s} s)…`);
        let b;
        try {
          b = ours(await sessionFetch(`/v1/sessions/${s.id}/frames`, { method: "POST", body: JSON.stringify(frameBody(await fileBase64(file), file, t_s, f.n)) }));
        } catch (err) {
          // an error replaces the previous result: the last frame's table goes, the frame is listed as refused
          f.status = "error"; f.error = String(err.message || err);
          clearSessionResult();
          setSessionStatus(f.error, "error");
          return;
        }
        state.lastConvergence = b.pose.grid_convergence_deg || 0;
        f.status = b.status; f.likelihood = b.scores.likelihood; f.prior_from = b.prior_from;
        f.filtered = trackPose(b.filtered); f.answer = { x: b.pose.position_local[0], y: b.pose.position_local[1], acc: b.accuracy.horizontal_m };
        showFrameResult(b, f);
        if ($("session-auto-smooth").checked) {
          try { await fetchSmoothed(); } catch (err) { s.smoothed = null; setSessionStatus(String(err.message || err), "error"); return; }
        }
        setSessionStatus(`Frame ${f.n + 1}: ${b.status}, filtered ±${fmt(b.filtered ? b.filtered.horizontal_accuracy_m : null, 1)} m in ${fmt(b.timing_s.total_s, 2)} s`, b.status);
        t_s += dt;
        $("frame-t").value = String(t_s);
        redraw();
      }
    } finally {
      redraw(); sessionButtons(false);
    }
  }
  $("session-form").addEventListener("submit", sendFrames);
  $("session-start").addEventListener("click", startSession);
  $("session-smooth").addEventListener("click", async () => {
    sessionButtons(true);
    try { await fetchSmoothed(); setSessionStatus(`Smoothed track: ${state.session.smoothed.filter(Boolean).length} poses.`, "ok"); } catch (err) {
      state.session.smoothed = null; setSessionStatus(String(err.message || err), "error");
    } finally { redraw(); sessionButtons(false); }
  });
  $("session-end").addEventListener("click", async () => {
    sessionButtons(true);
    try {
      await sessionFetch(`/v1/sessions/${state.session.id}`, { method: "DELETE" });
      state.session.ended = true; $("session-id").textContent = `session ${state.session.id} ended (its track stays drawn until the next start)`;
      setSessionStatus("Session ended.", "ok");
    } catch (err) { setSessionStatus(String(err.message || err), "error"); } finally { redraw(); sessionButtons(false); }
  });

  // a read-only hook for tests and the console: the session as drawn (local metres and canvas pixels)
  window.semvpsViewer = {
    session() {
      const s = state.session;
      if (!s) return null;
      const px = (p) => (p && state.view ? toPx(p.x, p.y) : null);
      return { id: s.id, ended: s.ended, frames: s.frames.map((f) => ({ t_s: f.t_s, name: f.name, status: f.status, error: f.error || null,
        gnss: f.gnss ? [f.gnss.x, f.gnss.y] : null, filtered: f.filtered ? [f.filtered.x, f.filtered.y] : null,
        yaw_deg: f.filtered ? f.filtered.yaw : null, accuracy_m: f.filtered ? f.filtered.acc : null, likelihood: f.likelihood ?? null,
        smoothed: f.smoothed ? [f.smoothed.x, f.smoothed.y] : null, filtered_px: px(f.filtered), gnss_px: px(f.gnss) })),
        smoothed: (s.smoothed || []).map((p) => (p ? [p.x, p.y] : null)) };
    },
  };

  // --- start -----------------------------------------------------------------------------------
  async function start() {
    try {
      $("apikey").value = localStorage.getItem("semvps-api-key") || "";
    } catch (_) { /* storage may be off */ }
    $("apikey").addEventListener("change", () => { try { localStorage.setItem("semvps-api-key", $("apikey").value); } catch (_) { } load(); });
    const h = await fetch("/healthz").then((r) => r.json());
    $("auth").hidden = !h.auth_required;
    await load();
  }
  async function load() {
    try {
      const [info, map] = await Promise.all([getJSON("/v1/info"), getJSON("/v1/map")]);
      state.info = info; state.map = map;
      $("scene-info").textContent = `scene ${info.scene.name} · ${info.crs || "no CRS"} · ${info.class_set} classes · v${info.version}`;
      const label = (p) => p.radius_m === null ? `${p.name} (from the GNSS accuracy)` : `${p.name} (${p.radius_m} m, ±${p.yaw_range_deg}°)`;
      $("preset").innerHTML = info.presets.map((p) => `<option value="${p.name}"${p.name === info.default_preset ? " selected" : ""}>${label(p)}</option>`).join("");
      $("classes").innerHTML = info.classes.map((c) => `<span><i style="background:rgb(${c.color})"></i>${c.name}</span>`).join("") + `<span><i style="background:#fff"></i>void</span>`;
      const [[x0, y0], [x1, y1]] = map.bounds_local;
      fitView(x0, y0, x1, y1);
      if (!$("lat").value && map.lonlat_from_local) {
        const c = lonlatFromLocal((x0 + x1) / 2, (y0 + y1) / 2);
        $("lat").value = c.lat.toFixed(7); $("lon").value = c.lon.toFixed(7);
      }
      updatePriorFromForm();
      document.body.dataset.state = "ready";
    } catch (err) {
      setStatus(String(err.message || err), "error");
      document.body.dataset.state = "error";
    }
  }
  start();
})();
