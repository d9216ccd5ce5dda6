// Chase-car dashboard for the strategist service. Plain JS, no build step, no other host.
//
// The read token comes from the URL fragment (/#token=...: browsers never send the
// fragment) and is kept in sessionStorage for this tab; it leaves the page only as an
// Authorization header. Live updates: GET /v1/stream is text/event-stream, read with
// fetch() and a stream reader (EventSource cannot send an Authorization header).
"use strict";

(() => {
  const KEY = "strategist.readToken";
  const SVGNS = "http://www.w3.org/2000/svg";
  const STALE_TELEMETRY_S = 300;      // no telemetry for this long while racing: say so
  const WATCHDOG_MS = 35000;          // the server sends at least a heartbeat every 10 s
  const TRACE_REFRESH_MS = 5 * 60000; // re-read the server's trace after a reconnect at most this often
  const MAX_TRACE = 20000;

  const S = {
    token: null, route: null, plan: null, snap: null, trace: [], offsetMs: 0,
    lastTraceFetch: 0, conn: "connecting", auth: null, wake: null,
  };

  const $ = (id) => document.getElementById(id);

  // ------------------------------------------------------------------ token
  function takeToken() {
    const m = /(?:^#|&)token=([^&]*)/.exec(location.hash);
    if (m) {
      let t = "";
      try { t = decodeURIComponent(m[1]).trim(); } catch (e) { t = ""; }
      if (t) sessionStorage.setItem(KEY, t);
      // Out of the address bar, the history and any bookmark.
      history.replaceState(null, "", location.pathname + location.search);
    }
    S.token = sessionStorage.getItem(KEY);
    return S.token;
  }

  class AuthError extends Error {
    constructor(status) { super(status === 401 ? "no token" : "token refused"); this.status = status; }
  }

  function headers(extra) {
    return Object.assign({ Authorization: "Bearer " + S.token }, extra || {});
  }

  async function api(path) {
    const res = await fetch(path, { headers: headers({ Accept: "application/json" }), cache: "no-store" });
    if (res.status === 401 || res.status === 403) throw new AuthError(res.status);
    if (!res.ok) throw new Error(path + ": HTTP " + res.status);
    return res.json();
  }

  function showAuth(status) {
    const url = location.origin + "/#token=READ_TOKEN";
    const box = $("message");
    box.textContent = "";
    const p1 = document.createElement("p");
    p1.textContent = status === 403
      ? "The token of this tab was refused (wrong or old token)."
      : "This screen needs the service's read token.";
    const p2 = document.createElement("p");
    p2.append("Open it as ");
    const c = document.createElement("code");
    c.textContent = url;
    p2.append(c, " with the read token after #token= (the token stays in this tab and is never sent in the address).");
    box.append(p1, p2);
    box.hidden = false;
    $("board").hidden = true;
    setBanner("bad", status === 403 ? "Token refused: open the page with #token=" : "No token: open the page with #token=");
    setConn("no token", "down");
  }

  function hideAuth() {
    $("message").hidden = true;
    $("board").hidden = false;
  }

  function waitForToken() {
    return new Promise((resolve) => { S.wake = resolve; });
  }

  window.addEventListener("hashchange", () => {
    if (takeToken() && S.wake) { const w = S.wake; S.wake = null; w(); }
  });

  // ------------------------------------------------------------------ stream
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

  async function stream() {
    const ctl = new AbortController();
    let dog = setTimeout(() => ctl.abort(), WATCHDOG_MS);
    const res = await fetch("/v1/stream", {
      headers: headers({ Accept: "text/event-stream" }), cache: "no-store", signal: ctl.signal,
    });
    if (res.status === 401 || res.status === 403) { clearTimeout(dog); throw new AuthError(res.status); }
    if (!res.ok || !res.body) { clearTimeout(dog); throw new Error("stream: HTTP " + res.status); }
    setConn("live", "live");
    const reader = res.body.getReader();
    const dec = new TextDecoder();
    let buf = "";
    try {
      for (;;) {
        const { value, done } = await reader.read();
        if (done) return;
        clearTimeout(dog);
        dog = setTimeout(() => ctl.abort(), WATCHDOG_MS);
        buf += dec.decode(value, { stream: true }).replace(/\r\n?/g, "\n");
        let i;
        while ((i = buf.indexOf("\n\n")) >= 0) {
          const frame = buf.slice(0, i);
          buf = buf.slice(i + 2);
          onFrame(frame);
        }
      }
    } finally {
      clearTimeout(dog);
      ctl.abort();
    }
  }

  function onFrame(frame) {
    let ev = "message";
    const data = [];
    for (const line of frame.split("\n")) {
      if (!line || line[0] === ":") continue;
      const j = line.indexOf(":");
      const field = j < 0 ? line : line.slice(0, j);
      let v = j < 0 ? "" : line.slice(j + 1);
      if (v[0] === " ") v = v.slice(1);
      if (field === "event") ev = v;
      else if (field === "data") data.push(v);
    }
    if (!data.length) return;
    let msg;
    try { msg = JSON.parse(data.join("\n")); } catch (e) { return; }
    if (ev === "plan") { S.plan = msg; render(); }
    else if (ev === "state") onState(msg);
  }

  function onState(msg) {
    S.snap = msg;
    const t = Date.parse(msg.server_time);
    if (isFinite(t)) S.offsetMs = t - Date.now();
    const st = msg.state || {};
    if (st.time && st.distance_km != null) addTrace(Date.parse(st.time), st.distance_km, st.speed_kmh, st.soc);
    render();
  }

  function addTrace(t, km, v, soc) {
    const last = S.trace[S.trace.length - 1];
    if (!isFinite(t) || (last && t <= last.t)) return;
    S.trace.push({ t, km, v, soc });
    if (S.trace.length > MAX_TRACE) S.trace.splice(0, S.trace.length - MAX_TRACE);
  }

  function mergeTrace(tr) {
    const pts = [];
    for (let i = 0; i < tr.time.length; i++) {
      pts.push({ t: Date.parse(tr.time[i]), km: tr.distance_km[i], v: tr.speed_kmh[i], soc: tr.soc[i] });
    }
    const lastT = pts.length ? pts[pts.length - 1].t : -Infinity;
    S.trace = pts.concat(S.trace.filter((p) => p.t > lastT)).slice(-MAX_TRACE);
  }

  async function fetchTrace() {
    const tr = await api("/v1/trace");
    mergeTrace(tr);
    S.lastTraceFetch = Date.now();
    if (!tr.complete) {
      // The service is still reading the day back from its flight log: ask again soon.
      S.lastTraceFetch = 0;
      setTimeout(() => { fetchTrace().then(render).catch(() => {}); }, 3000);
    }
  }

  async function run() {
    let backoff = 1000;
    for (;;) {
      if (!takeToken()) {
        showAuth(401);
        await waitForToken();
        continue;
      }
      try {
        if (!S.route) S.route = await api("/v1/route");
        if (Date.now() - S.lastTraceFetch > TRACE_REFRESH_MS) await fetchTrace();
        hideAuth();
        render();
        await stream(); // returns when the server ends the stream (its lifetime, or a restart)
        backoff = 1000; // the stream's lifetime is over: reconnect (the status stays as it is)
        await sleep(300);
      } catch (e) {
        if (e instanceof AuthError) {
          sessionStorage.removeItem(KEY);
          S.token = null;
          showAuth(e.status);
          await waitForToken();
          continue;
        }
        setConn("offline: retrying", "down");
        await sleep(backoff);
        backoff = Math.min(backoff * 2, 10000);
      }
    }
  }

  // ------------------------------------------------------------------ formatting
  const num = (x) => typeof x === "number" && isFinite(x);
  const pct = (x, d = 1) => (num(x) ? (100 * x).toFixed(d) : "\u2013");

  function fmtDur(s) {
    if (!num(s)) return "?";
    s = Math.max(0, s);
    if (s < 90) return Math.round(s) + " s";
    if (s < 90 * 60) return Math.round(s / 60) + " min";
    if (s < 48 * 3600) {
      const h = Math.floor(s / 3600), m = Math.round((s - 3600 * h) / 60);
      return h + " h " + String(m).padStart(2, "0") + " min";
    }
    return Math.floor(s / 86400) + " d " + Math.round((s % 86400) / 3600) + " h";
  }

  function fmtTime(iso) {
    const d = new Date(iso);
    if (!isFinite(d)) return "?";
    const opts = { weekday: "short", hour: "2-digit", minute: "2-digit", hour12: false };
    const tz = S.plan && S.plan.timezone;
    try { return new Intl.DateTimeFormat("en-GB", Object.assign({ timeZone: tz || undefined }, opts)).format(d); }
    catch (e) { return new Intl.DateTimeFormat("en-GB", opts).format(d); }
  }

  const serverNow = () => Date.now() + S.offsetMs;

  function interp(x, xs, ys) {
    if (!xs || !xs.length || x < xs[0] || x > xs[xs.length - 1]) return null;
    let lo = 0, hi = xs.length - 1;
    while (hi - lo > 1) { const mid = (lo + hi) >> 1; if (xs[mid] <= x) lo = mid; else hi = mid; }
    const dx = xs[hi] - xs[lo];
    const y0 = ys[lo], y1 = ys[hi];
    if (!num(y0) || !num(y1)) return num(y0) ? y0 : null;
    return dx > 0 ? y0 + (y1 - y0) * (x - xs[lo]) / dx : y0;
  }

  // ------------------------------------------------------------------ status
  function setConn(text, cls) {
    const el = $("conn");
    el.textContent = text;
    el.className = "conn " + (cls || "");
  }

  function setBanner(level, text, small) {
    const el = $("plan-status");
    el.className = "banner " + level;
    el.textContent = text;
    if (small) {
      const s = document.createElement("small");
      s.textContent = small;
      el.append(s);
    }
  }

  function renderStatus() {
    const snap = S.snap;
    if (!snap) { setBanner("warn", "Waiting for the service\u2026"); return; }
    const plan = snap.plan, fail = snap.last_failure, st = snap.state || {};
    const now = serverNow();
    const tel = st.time ? (now - Date.parse(st.time)) / 1000 : null;
    const telText = st.time ? "last telemetry " + fmtDur(tel) + " ago (" + fmtTime(st.time) + ")"
                            : "no telemetry yet";
    const racing = !["night", "finished", "before-start"].includes(st.parked_reason);
    const telStale = st.time && racing && tel > STALE_TELEMETRY_S;
    if (!plan) {
      setBanner(fail ? "bad" : "warn", "No plan yet" + (fail ? ": the last re-plan FAILED" : ": the first plan is being made"),
                (fail ? fail + " \u00b7 " : "") + telText);
      return;
    }
    const age = (now - Date.parse(plan.created_at)) / 1000;
    const good = plan.status === "optimal" || plan.status === "baseline";
    let level = "ok", head = "Plan " + plan.status + ", made " + fmtDur(age) + " ago";
    const parts = [];
    if (plan.status === "baseline") parts.push("constant speed: the optimiser was slower");
    if (!good) { level = "bad"; head = "Plan " + plan.status.toUpperCase().replace("_", " ") + ", made " + fmtDur(age) + " ago"; }
    if (plan.message && !good) parts.push(plan.message);
    if (fail) { level = "bad"; head += " \u00b7 the last re-plan FAILED"; parts.push(fail); }
    // The server's rule (its plan summary's stale_after_s), applied here as the plan ages between events.
    if (num(plan.stale_after_s) && age > plan.stale_after_s) { if (level === "ok") level = "warn"; head += " \u00b7 STALE"; }
    const off = socOffPlan();
    if (off != null) {
      if (level === "ok") level = "warn";
      head += " \u00b7 OFF PLAN: SoC " + Math.abs(100 * off).toFixed(1) + " pts " + (off < 0 ? "below" : "above");
    }
    if (telStale) { if (level === "ok") level = "warn"; head += " \u00b7 NO TELEMETRY"; }
    parts.push(telText);
    setBanner(level, head, parts.join(" \u00b7 "));
  }

  function planSocHere() {
    const st = (S.snap && S.snap.state) || {};
    const p = S.snap && S.snap.plan ? S.plan : null;
    if (!p || !num(st.distance_km)) return null;
    return interp(st.distance_km, p.nodes.distance_km, p.nodes.soc);
  }

  // Measured minus planned SoC where the car is, if beyond the event's re-plan threshold.
  function socOffPlan() {
    const st = (S.snap && S.snap.state) || {};
    const here = planSocHere();
    const limit = S.plan && num(S.plan.soc_deviation) ? S.plan.soc_deviation : 0.04;
    if (here == null || !num(st.soc)) return null;
    const d = st.soc - here;
    return Math.abs(d) > limit ? d : null;
  }

  // ------------------------------------------------------------------ tiles
  function setValue(id, text, isText) {
    const el = $(id);
    el.textContent = text;
    el.classList.toggle("text", !!isText);
  }

  function renderTiles() {
    if (!S.snap) return;
    const snap = S.snap;
    const st = snap.state || {};
    const adv = snap.advice;
    const noPlan = !snap.plan;
    // Target speed
    if (adv && num(adv.target_speed_kmh)) setValue("target-speed-value", adv.target_speed_kmh.toFixed(0));
    else setValue("target-speed-value", noPlan ? "no plan yet" : "\u2013", true);
    $("measured-speed").textContent = num(st.speed_kmh) ? st.speed_kmh.toFixed(0) : "\u2013";
    const notes = [];
    if (adv && num(adv.speed_limit_kmh)) notes.push("limit " + adv.speed_limit_kmh.toFixed(0) + " km/h");
    if (st.parked) notes.push("parked: " + (st.parked_reason || "stopped") + (st.at_stop ? " at " + st.at_stop : ""));
    if (num(st.distance_km)) notes.push("km " + st.distance_km.toFixed(1));
    if (snap.advice_error) notes.push(snap.advice_error);
    $("target-speed-note").textContent = notes.join(" \u00b7 ");

    // SoC
    if (num(st.soc)) setValue("soc-value", pct(st.soc));
    else setValue("soc-value", "no telemetry", true);
    const p = S.plan;
    const planSoc = noPlan ? null : planSocHere();
    $("soc-plan").textContent = planSoc == null ? "\u2013" : pct(planSoc) + " %";
    const m = $("soc-margin");
    if (planSoc != null && num(st.soc)) {
      const d = 100 * (st.soc - planSoc);
      m.textContent = (d >= 0 ? "+" : "\u2212") + Math.abs(d).toFixed(1) + " pts";
      m.className = d >= -1 ? "pos" : "neg";
    } else { m.textContent = ""; m.className = ""; }
    const risk = snap.risk != null ? snap.risk : (p ? p.risk : null);
    const riskText = describeRisk(risk);
    $("soc-risk").textContent = riskText && !riskText.startsWith("P10") ? "risk: " + riskText : riskText;
    $("soc-risk").hidden = !riskText;
    const sn = [];
    if (p && num(p.soc_min)) {
      let floorText = "floor " + pct(p.soc_min, 0) + " %";
      if (num(st.soc)) floorText += ", " + (100 * (st.soc - p.soc_min)).toFixed(1) + " pts above";
      sn.push(floorText);
    }
    if (!riskText && p && p.totals && num(p.totals.min_soc)) sn.push("plan low " + pct(p.totals.min_soc, 0) + " % at km " + Math.round(p.totals.min_soc_km));
    const socNote = $("soc-note");
    socNote.textContent = sn.join(" \u00b7 ");

    // Next stop, camp
    const ns = adv && adv.next_stop;
    if (noPlan) {
      $("next-stop-name").textContent = "no plan yet";
      $("next-stop-eta").textContent = "";
      $("next-stop-soc").textContent = "";
      $("camp").textContent = "";
    } else if (adv) {
      if (ns) {
        $("next-stop-name").textContent = ns.name;
        const ref = st.time ? Date.parse(st.time) : serverNow();
        const inS = (Date.parse(ns.eta) - ref) / 1000;
        const kmTo = num(st.distance_km) ? Math.max(0, ns.km - st.distance_km) : null;
        $("next-stop-eta").textContent = "ETA " + fmtTime(ns.eta) + (num(inS) && inS > 0 ? " (in " + fmtDur(inS) + ")" : "")
          + (kmTo != null ? ", " + kmTo.toFixed(0) + " km" : "");
        $("next-stop-soc").textContent = "arrive with " + pct(ns.soc_arrival) + " % SoC";
      } else {
        $("next-stop-name").textContent = "no more stops";
        $("next-stop-eta").textContent = p && p.totals && p.totals.finish_time ? "finish " + fmtTime(p.totals.finish_time) : "";
        $("next-stop-soc").textContent = "";
      }
      const c = adv.camp_today;
      $("camp").textContent = c
        ? "Camp today: km " + c.km.toFixed(0) + ", arrive " + pct(c.soc, 0) + " %, " + pct(c.soc_morning, 0) + " % by morning"
        : "No camp today (finish, or the day is over)";
    }
  }

  function describeRisk(risk) {
    if (risk == null) return "";
    if (typeof risk !== "object") return String(risk);
    const mem = risk.members;
    if (mem && num(mem.members) && num(mem.holding)) { // an ensemble: said in members
      let t = "floor holds in " + mem.holding + " of " + mem.members + " members";
      if (mem.holding < mem.members && num(mem.breach_km_min)) {
        const days = Array.isArray(mem.breach_days) && mem.breach_days.length ? " on day " + mem.breach_days[0] : "";
        t += "; the first fails" + days + " at km " + Math.round(mem.breach_km_min);
      }
      return t;
    }
    if (num(risk.p10_margin_soc)) { // the planner's RiskSummary
      const m = 100 * risk.p10_margin_soc;
      let t = "P10 sun: floor " + (m >= 0 ? "+" : "\u2212") + Math.abs(m).toFixed(1) + " pts"
        + (num(risk.p10_margin_km) ? " at km " + Math.round(risk.p10_margin_km) : "");
      if (num(risk.probability_below_floor)) t += ", " + (100 * risk.probability_below_floor).toFixed(0) + " % chance below";
      return t;
    }
    const out = [];
    for (const [k, v] of Object.entries(risk)) {
      if (out.length >= 2) break;
      if (typeof v === "number") out.push(k.replace(/_/g, " ") + " " + (Math.abs(v) < 1 ? v.toFixed(3) : v.toFixed(1)));
      else if (typeof v === "string" || typeof v === "boolean") out.push(k.replace(/_/g, " ") + " " + v);
    }
    return out.join(", ");
  }

  // ------------------------------------------------------------------ svg helpers
  function el(tag, attrs, parent, text) {
    const e = document.createElementNS(SVGNS, tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text != null) e.textContent = text;
    if (parent) parent.appendChild(e);
    return e;
  }

  function sizeOf(svg) {
    const r = svg.getBoundingClientRect();
    const w = Math.max(100, Math.round(r.width)), h = Math.max(80, Math.round(r.height));
    svg.setAttribute("viewBox", "0 0 " + w + " " + h);
    svg.textContent = "";
    return [w, h];
  }

  function path(pts) {
    let d = "", pen = false;
    for (const pt of pts) {
      if (pt == null) { pen = false; continue; }
      d += (pen ? "L" : "M") + pt[0].toFixed(1) + " " + pt[1].toFixed(1);
      pen = true;
    }
    return d;
  }

  function niceStep(span, n) {
    const raw = span / Math.max(1, n);
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 2.5, 5, 10]) if (m * mag >= raw) return m * mag;
    return 10 * mag;
  }

  // ------------------------------------------------------------------ map
  function renderMap() {
    const svg = $("map-svg");
    const [w, h] = sizeOf(svg);
    const r = S.route;
    if (!r) { el("text", { x: 10, y: 30, class: "empty" }, svg, "loading route\u2026"); return; }
    const st = (S.snap && S.snap.state) || {};
    const lat0 = r.lat.reduce((a, b) => a + b, 0) / r.lat.length;
    const k = Math.cos(lat0 * Math.PI / 180);
    const xs = r.lon.map((x) => x * k), ys = r.lat.map((y) => -y);
    const minX = Math.min(...xs), maxX = Math.max(...xs), minY = Math.min(...ys), maxY = Math.max(...ys);
    // The road fills the panel; a label goes on the side with more room (the route runs
    // from the top left to the bottom right), and never on top of the one before it.
    const padX = Math.min(60, w * 0.16), padT = 20, padB = 20;
    const sc = Math.min((w - 2 * padX) / Math.max(1e-6, maxX - minX), (h - padT - padB) / Math.max(1e-6, maxY - minY));
    const ox = padX + ((w - 2 * padX) - sc * (maxX - minX)) / 2, oy = padT + ((h - padT - padB) - sc * (maxY - minY)) / 2;
    const P = (lat, lon) => [ox + sc * (lon * k - minX), oy + sc * (-lat - minY)];
    const lastY = { left: -1e9, right: -1e9 };
    const label = (q, text) => {
      const t = el("text", { x: q[0] + 13, y: q[1] + 6, class: "map-label halo" }, svg, text);
      const len = t.getComputedTextLength();
      const roomR = w - 4 - (q[0] + 13), roomL = q[0] - 13 - 4;
      const side = len <= roomR || roomR >= roomL ? "right" : "left";
      const room = side === "right" ? roomR : roomL;
      if (len > room) t.style.fontSize = Math.max(12, Math.floor(16 * room / len)) + "px"; // a narrow map
      const y = Math.max(q[1] + 6, lastY[side] + 19);
      lastY[side] = y;
      t.setAttribute("y", y);
      if (side === "left") { t.setAttribute("x", q[0] - 13); t.setAttribute("text-anchor", "end"); }
    };
    const all = r.lat.map((la, i) => P(la, r.lon[i]));
    el("path", { d: path(all), class: "route-all" }, svg);
    const carKm = num(st.distance_km) ? st.distance_km : null;
    if (carKm != null) {
      const done = [];
      for (let i = 0; i < r.km.length && r.km[i] <= carKm; i++) done.push(all[i]);
      const cl = interp(carKm, r.km, r.lat), co = interp(carKm, r.km, r.lon);
      if (cl != null) done.push(P(cl, co));
      el("path", { d: path(done), class: "route-done" }, svg);
    }
    // start, control stops, finish, in order along the road
    const s0 = P(r.lat[0], r.lon[0]);
    el("rect", { x: s0[0] - 7, y: s0[1] - 7, width: 14, height: 14, class: "end-dot" }, svg);
    label(s0, "Start");
    const adv = S.snap && S.snap.advice;
    const nextName = adv && adv.next_stop ? adv.next_stop.name : null;
    for (const cs of r.control_stops) {
      const q = P(cs.lat, cs.lon);
      el("circle", { cx: q[0], cy: q[1], r: 7, class: "stop-dot" + (cs.name === nextName ? " next" : "") }, svg);
      label(q, cs.name);
    }
    const f = [interp(r.finish_km, r.km, r.lat), interp(r.finish_km, r.km, r.lon)];
    if (f[0] != null) {
      const fp = P(f[0], f[1]);
      el("rect", { x: fp[0] - 7, y: fp[1] - 7, width: 14, height: 14, class: "end-dot" }, svg);
      label(fp, "Finish");
    }
    const camp = adv && adv.camp_today;
    if (camp) {
      const q = P(camp.lat, camp.lon);
      const mark = el("path", { d: `M${q[0]} ${q[1] - 11}L${q[0] + 10} ${q[1] + 7}L${q[0] - 10} ${q[1] + 7}Z`,
                                class: "camp-mark" }, svg);
      el("title", {}, mark, "camp today, km " + camp.km.toFixed(0));
    }
    if (carKm != null) {
      const cl = interp(Math.min(carKm, r.km[r.km.length - 1]), r.km, r.lat), co = interp(Math.min(carKm, r.km[r.km.length - 1]), r.km, r.lon);
      if (cl != null) {
        const q = P(cl, co);
        el("circle", { cx: q[0], cy: q[1], r: 11, class: "car-dot" }, svg);
      }
    }
    $("map-caption").textContent = carKm != null
      ? "km " + carKm.toFixed(0) + " of " + r.finish_km.toFixed(0)
      : r.finish_km.toFixed(0) + " km";
  }

  // ------------------------------------------------------------------ charts
  function chartWindow() {
    const st = (S.snap && S.snap.state) || {};
    const p = S.snap && S.snap.plan ? S.plan : null;
    const carKm = num(st.distance_km) ? st.distance_km : null;
    const tr = S.trace;
    const recent = tr.length ? tr.filter((q) => q.t >= tr[tr.length - 1].t - 12 * 3600e3) : [];
    let x0 = Infinity, x1 = -Infinity;
    if (p && p.nodes.distance_km.length) {
      const nk = p.nodes.distance_km;
      x0 = nk[0];
      const ref = carKm != null ? carKm : nk[0];
      const camp = (p.camps || []).find((c) => c.km > ref + 1);
      x1 = camp ? camp.km : nk[nk.length - 1];
      x1 = Math.min(Math.max(x1, ref + 50), nk[nk.length - 1]);
    }
    if (recent.length) { x0 = Math.min(x0, recent[0].km); x1 = Math.max(x1, recent[recent.length - 1].km); }
    if (carKm != null) { x0 = Math.min(x0, carKm); x1 = Math.max(x1, carKm); x0 = Math.max(x0, carKm - 900); }
    if (!isFinite(x0) || !isFinite(x1)) return null;
    if (x1 - x0 < 20) { x1 = x0 + 20; }
    return [x0, x1];
  }

  function drawChart(svg, o) {
    const [w, h] = sizeOf(svg);
    if (!o.win) { el("text", { x: 16, y: 34, class: "empty" }, svg, o.empty); return; }
    const [x0, x1] = o.win, [y0, y1] = o.y;
    const L = 56, R = 14, T = 22, B = 30;
    const X = (x) => L + (w - L - R) * (x - x0) / (x1 - x0);
    const Y = (y) => T + (h - T - B) * (1 - (y - y0) / (y1 - y0));
    const clip = "clip-" + svg.id;
    const defs = el("defs", {}, svg);
    const cp = el("clipPath", { id: clip }, defs);
    el("rect", { x: L, y: T, width: w - L - R, height: h - T - B }, cp);
    const axis = el("g", { class: "axis" }, svg);
    const ys = niceStep(y1 - y0, Math.max(3, Math.floor((h - T - B) / 40)));
    for (let y = Math.ceil(y0 / ys) * ys; y <= y1 + 1e-9; y += ys) {
      el("line", { x1: L, x2: w - R, y1: Y(y), y2: Y(y), class: "gridline" }, axis);
      el("text", { x: L - 8, y: Y(y) + 6, "text-anchor": "end" }, axis, String(Math.round(y)));
    }
    const xs = niceStep(x1 - x0, Math.max(2, Math.floor((w - L - R) / 110)));
    for (let x = Math.ceil(x0 / xs) * xs; x <= x1 + 1e-9; x += xs) {
      el("line", { x1: X(x), x2: X(x), y1: T, y2: h - B, class: "gridline" }, axis);
      el("text", { x: X(x), y: h - 8, "text-anchor": "middle" }, axis, (x === Math.ceil(x0 / xs) * xs ? "km " : "") + Math.round(x));
    }
    const g = el("g", { "clip-path": `url(#${clip})` }, svg);
    for (const s of o.stops || []) {
      if (s.km < x0 || s.km > x1) continue;
      el("line", { x1: X(s.km), x2: X(s.km), y1: T, y2: h - B, class: "stop-line" }, g);
      if (o.labelStops) {
        const right = X(s.km) > w - R - 130; // near the right edge the name goes to the left of its line
        el("text", { x: X(s.km) + (right ? -4 : 4), y: T + 16, "text-anchor": right ? "end" : "start",
                     class: "stop-label halo" }, g, s.name);
      }
    }
    for (const s of o.series) {
      const pts = s.pts.map((q) => (q == null ? null : [X(q[0]), Y(q[1])]));
      el("path", { d: path(pts), class: s.cls }, g);
    }
    if (o.car != null && o.car >= x0 && o.car <= x1) el("line", { x1: X(o.car), x2: X(o.car), y1: T, y2: h - B, class: "car-line" }, g);
    el("rect", { x: L, y: T, width: w - L - R, height: h - T - B, class: "frame" }, svg);
  }

  function stepSeries(starts, ends, vals, x0, x1) {
    const out = [];
    for (let i = 0; i < starts.length; i++) {
      if (ends[i] < x0 || starts[i] > x1) continue;
      const v = vals[i];
      if (!num(v)) { out.push(null); continue; }
      out.push([starts[i], v], [ends[i], v]);
    }
    return out;
  }

  function band(km, lo, hi, win) {
    // A closed outline (in %) between two SoC series over the chart's window: up along hi, back along lo.
    const up = [], down = [];
    for (let i = 0; i < km.length; i++) {
      if (km[i] < win[0] - 10 || km[i] > win[1] + 10 || !num(lo[i]) || !num(hi[i])) continue;
      up.push([km[i], 100 * hi[i]]);
      down.push([km[i], 100 * lo[i]]);
    }
    return up.length > 1 ? up.concat(down.reverse()) : [];
  }

  function measured(key, scale, win) {
    const out = [];
    let prev = null;
    for (const q of S.trace) {
      if (q.km < win[0] - 1 || q.km > win[1] + 1 || !num(q[key])) continue;
      if (prev && q.t - prev.t > 15 * 60e3) out.push(null); // no telemetry for a while: no line across the gap
      out.push([q.km, scale * q[key]]);
      prev = q;
    }
    return out;
  }

  function renderCharts() {
    const win = chartWindow();
    const st = (S.snap && S.snap.state) || {};
    const p = S.snap && S.snap.plan ? S.plan : null;
    const stops = S.route ? S.route.control_stops : [];
    const car = num(st.distance_km) ? st.distance_km : null;
    const empty = S.snap && !S.snap.plan ? "no plan yet" : "waiting for data\u2026";
    const sSeries = [], cSeries = [];
    let vmax = 100;
    if (win && p) {
      const sg = p.segments;
      const lim = stepSeries(sg.start_km, sg.end_km, sg.speed_limit_kmh, win[0], win[1]);
      sSeries.push({ pts: lim, cls: "limit-line" });
      sSeries.push({ pts: stepSeries(sg.start_km, sg.end_km, sg.mean_speed_kmh, win[0], win[1]), cls: "plan-line" });
      for (const q of lim) if (q) vmax = Math.max(vmax, q[1]);
      const fan = p.risk && p.risk.members;
      if (fan && Array.isArray(fan.fan_km) && fan.fan_km.length > 1) {
        // The plan under every member of the ensemble: the whole spread, and P10 to P90 darker.
        cSeries.push({ pts: band(fan.fan_km, fan.fan_soc_min, fan.fan_soc_max, win), cls: "fan-outer" });
        cSeries.push({ pts: band(fan.fan_km, fan.fan_soc_p10, fan.fan_soc_p90, win), cls: "fan-inner" });
      }
      $("fan-legend").hidden = !(fan && Array.isArray(fan.fan_km) && fan.fan_km.length > 1);
      const nk = p.nodes.distance_km, ns = p.nodes.soc;
      const ps = [];
      for (let i = 0; i < nk.length; i++) if (nk[i] >= win[0] - 10 && nk[i] <= win[1] + 10 && num(ns[i])) ps.push([nk[i], 100 * ns[i]]);
      cSeries.push({ pts: ps, cls: "plan-line" });
      if (num(p.soc_min)) cSeries.push({ pts: [[win[0], 100 * p.soc_min], [win[1], 100 * p.soc_min]], cls: "floor-line" });
    }
    if (win) {
      const mv = measured("v", 1, win);
      for (const q of mv) if (q) vmax = Math.max(vmax, q[1]);
      sSeries.push({ pts: mv, cls: "meas-line" });
      cSeries.push({ pts: measured("soc", 100, win), cls: "meas-line" });
    }
    const top = Math.ceil((vmax + 5) / 20) * 20;
    drawChart($("speed-svg"), { win: win && (p || S.trace.length) ? win : null, y: [0, top], series: sSeries,
                                stops, labelStops: true, car, empty });
    drawChart($("soc-svg"), { win: win && (p || S.trace.length) ? win : null, y: [0, 100], series: cSeries,
                              stops, car, empty });
  }

  // ------------------------------------------------------------------ render
  let pending = false;
  function render() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => {
      pending = false;
      try { renderStatus(); } catch (e) { console.error(e); }
      try { renderTiles(); } catch (e) { console.error(e); }
      try { renderMap(); } catch (e) { console.error(e); }
      try { renderCharts(); } catch (e) { console.error(e); }
    });
  }

  let resizeTimer = null;
  window.addEventListener("resize", () => { clearTimeout(resizeTimer); resizeTimer = setTimeout(render, 150); });
  setInterval(() => { if (S.snap) renderStatus(); }, 5000); // ages tick between events

  run();
})();
