/* lscem live page.  No libraries, no network beyond the lscem server that served it.
 *
 * The server pushes JSON over the WebSocket /ws: a "state" on connect, then a small
 * notice per change; images are fetched by URL (/img/live, /img/coded, /img/overview)
 * when a notice says a newer version exists -- one fetch in flight per image, so a slow
 * page simply skips to the newest.  View requests for the overview go back over the same
 * socket, at most one per animation frame.  Protocol: docs/live.md.
 */
'use strict';
(function () {
  const $ = (id) => document.getElementById(id);
  const TOKEN = new URLSearchParams(location.search).get('token');

  function withToken(path, extra) {
    const q = new URLSearchParams();
    if (TOKEN) q.set('token', TOKEN);
    if (extra) for (const k of Object.keys(extra)) q.set(k, String(extra[k]));
    const s = q.toString();
    return path + (s ? '?' + s : '');
  }
  function wsUrl() {
    return (location.protocol === 'https:' ? 'wss://' : 'ws://') + location.host + withToken('/ws');
  }

  // ------------------------------------------------------------------ state
  const S = {
    ws: null, you: null, everConnected: false, stopped: false,
    backoff: 500, retryAt: 0, retryTimer: null, lastMsg: 0, latencyMs: null,
    title: 'lscem live', info: {}, progress: {}, rows: new Map(), report: null,
    turnable: false, modes: [], limits: { zoom: [0.1, 20] },
    view: null, viewDefault: null, seq: 0, sentSeq: 0, sendScheduled: false, drag: null,
    showCoded: false, updated: null,
  };
  window.lscemLive = S;            // for a console (and the browser tests)

  const IMG = {};
  for (const kind of ['live', 'coded', 'overview']) {
    IMG[kind] = { kind, el: $(kind === 'overview' ? 'ov-img' : kind + '-img'), want: 0, shown: 0,
                  busy: false, url: null, metas: new Map(), meta: null };
  }

  // ------------------------------------------------------------------ helpers
  const isNum = (v) => typeof v === 'number' && isFinite(v);
  function fmt(v, d = 1) { return isNum(v) ? v.toFixed(d) : '–'; }
  function fmtSig(v) {
    if (!isNum(v)) return '–';
    const a = Math.abs(v);
    if (Number.isInteger(v) && a < 1e6) return String(v);
    if (a !== 0 && (a >= 1e5 || a < 1e-3)) return v.toExponential(1);
    if (a >= 100) return v.toFixed(0);
    if (a >= 10) return v.toFixed(1);
    return v.toFixed(2);
  }
  function wrap(deg) { let w = ((deg + 180) % 360 + 360) % 360 - 180; return Math.round(w * 1000) / 1000; }
  function clone(o) { return JSON.parse(JSON.stringify(o)); }
  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    if (attrs) for (const k of Object.keys(attrs)) e.setAttribute(k, attrs[k]);
    if (text !== undefined) e.textContent = text;
    return e;
  }
  const SVG = 'http://www.w3.org/2000/svg';
  function sv(tag, attrs, text) {
    const e = document.createElementNS(SVG, tag);
    if (attrs) for (const k of Object.keys(attrs)) e.setAttribute(k, attrs[k]);
    if (text !== undefined) e.textContent = text;
    return e;
  }
  function plural(n, w) { return n + ' ' + w + (n === 1 ? '' : 's'); }
  function clock(t) { return new Date(t).toLocaleTimeString([], { hour12: false }); }
  function windowText(w) { return Array.isArray(w) && w.length === 2 ? fmtSig(w[0]) + '–' + fmtSig(w[1]) : null; }

  // ------------------------------------------------------------------ connection
  function setConn(cls, text) {
    const c = $('conn');
    c.className = 'pill conn-' + cls;
    c.textContent = text;
    document.body.dataset.conn = cls;
  }
  function wsOpen() { return S.ws && S.ws.readyState === WebSocket.OPEN; }

  function connect() {
    clearTimeout(S.retryTimer);
    S.retryTimer = null;
    setConn('connecting', S.everConnected ? 'reconnecting…' : 'connecting…');
    let ws;
    try { ws = new WebSocket(wsUrl()); } catch (e) { scheduleReconnect(); return; }
    S.ws = ws;
    ws.onopen = () => {
      S.backoff = 500; S.stopped = false; S.everConnected = true; S.lastMsg = Date.now();
      setConn('ok', 'live');
    };
    ws.onmessage = onMessage;
    ws.onclose = () => { if (S.ws === ws) { S.ws = null; scheduleReconnect(); } };
    ws.onerror = () => { /* onclose follows */ };
  }
  function scheduleReconnect() {
    if (S.retryTimer) return;
    const delay = S.backoff;
    S.backoff = Math.min(S.backoff * 2, 10000);
    S.retryAt = Date.now() + delay;
    S.retryTimer = setTimeout(connect, delay);
    tickConn();
  }
  function tickConn() {
    if (wsOpen()) {
      if (Date.now() - S.lastMsg > 25000) { try { S.ws.close(); } catch (e) { /* ignore */ } }
      return;
    }
    if (!S.retryTimer) return;
    const s = Math.max(0, Math.ceil((S.retryAt - Date.now()) / 1000));
    setConn(S.stopped ? 'stopped' : 'down', (S.stopped ? 'server stopped' : 'disconnected') +
            (s > 0 ? ' · retry in ' + s + ' s' : ' · retrying'));
  }
  setInterval(tickConn, 500);
  setInterval(() => { if (wsOpen()) S.ws.send(JSON.stringify({ type: 'ping', t: Date.now() })); }, 10000);

  function onMessage(ev) {
    let m;
    try { m = JSON.parse(ev.data); } catch (e) { return; }
    if (!m || typeof m !== 'object') return;
    S.lastMsg = Date.now();
    switch (m.type) {
      case 'state': applyState(m); break;
      case 'live': case 'coded':
        wantImage(m.type, m);
        break;
      case 'overview': wantImage('overview', m); break;
      case 'progress': S.progress = m.progress || {}; touch(); renderProgress(); break;
      case 'quality':
        for (const r of m.rows || []) if (r && isNum(r.index)) S.rows.set(r.index, r);
        touch(); renderQuality(); renderProgress();
        break;
      case 'report': S.report = m.report; touch(); renderReport(); renderProgress(); break;
      case 'view':
        if (m.client !== S.you && m.view && !S.drag) { S.view = m.view; renderControls(); renderReadout(); }
        break;
      case 'view_error':
        showOvMsg('overview render failed: ' + (m.message || 'unknown error'));
        if (m.seq === S.sentSeq) busy(false);
        break;
      case 'error':
        showOvMsg(m.message || 'error');
        if (isNum(m.seq) && m.seq === S.sentSeq) busy(false);
        break;
      case 'pong': if (isNum(m.t)) S.latencyMs = Date.now() - m.t; renderFoot(); break;
      case 'bye': S.stopped = true; setConn('stopped', 'server stopped'); break;
      default: break;
    }
  }

  function touch() { S.updated = Date.now(); renderFoot(); }

  function applyState(m) {
    S.you = m.you;
    S.title = m.title || 'lscem live';
    S.info = m.info || {};
    S.progress = m.progress || {};
    S.rows = new Map();
    for (const r of m.quality || []) if (r && isNum(r.index)) S.rows.set(r.index, r);
    S.report = m.report || null;
    S.turnable = !!m.turnable;
    S.modes = m.modes || [];
    S.limits = m.limits || S.limits;
    S.viewDefault = m.view_default || S.viewDefault;
    if (!S.drag && m.view) S.view = clone(m.view);
    if (!S.view) S.view = clone(S.viewDefault || { rotate: [0, 0, 0], zoom: 1, mode: 'mip', window: null, tf: null });
    document.title = S.title;
    $('title').textContent = S.title;
    // a (re)connect: fetch each image once more (a restarted server counts from 1 again)
    for (const kind of Object.keys(IMG)) {
      const s = IMG[kind];
      s.shown = 0; s.want = 0;
      const meta = (m.images || {})[kind];
      if (meta) wantImage(kind, meta);
    }
    touch();
    renderInfo(); renderProgress(); renderQuality(); renderReport(); renderControls(); renderReadout();
  }

  // ------------------------------------------------------------------ images
  function wantImage(kind, meta) {
    const s = IMG[kind];
    if (!s || !meta || !isNum(meta.version)) return;
    s.metas.set(meta.version, meta);
    if (s.metas.size > 64) s.metas.delete(s.metas.keys().next().value);
    if (meta.version <= s.shown) return;
    s.want = Math.max(s.want, meta.version);
    if (kind === 'coded') $('live-toggle').hidden = false;
    if (!s.busy) loadImage(s);
  }

  async function loadImage(s) {
    s.busy = true;
    try {
      while (s.want > s.shown) {
        const target = s.want;
        const r = await fetch(withToken('/img/' + s.kind, { v: target }), { cache: 'no-store' });
        if (!r.ok) {
          if (r.status === 404) { s.shown = Math.max(s.shown, target); break; }
          throw new Error('HTTP ' + r.status);
        }
        const version = parseInt(r.headers.get('X-Lscem-Version'), 10) || target;
        const nz = parseInt(r.headers.get('X-Lscem-Nz'), 10);
        const blob = await r.blob();
        const u = URL.createObjectURL(blob);
        const probe = new Image();
        probe.src = u;
        try { await probe.decode(); } catch (e) { URL.revokeObjectURL(u); throw e; }
        const old = s.url;
        s.el.src = u;
        s.url = u;
        if (old) URL.revokeObjectURL(old);
        s.shown = Math.max(s.shown, version);
        const meta = s.metas.get(version) || { version, nz };
        s.meta = meta;
        s.el.dataset.version = String(version);
        s.el.dataset.nz = String(isNum(nz) ? nz : meta.nz);
        s.el.dataset.width = String(probe.naturalWidth);
        if (s.kind === 'overview') {
          s.el.dataset.seq = meta.seq == null ? '' : String(meta.seq);
          s.el.dataset.source = meta.source || '';
          const rot = meta.request ? meta.request.rotate : (meta.info && meta.info.rotate) ||
                      (S.viewDefault && S.viewDefault.rotate);
          s.el.dataset.rotate = rot ? rot.join(',') : '';
          if (meta.client === S.you && isNum(meta.seq) && meta.seq >= S.sentSeq) busy(false);
          if (meta.source === 'session' && S.sentSeq && meta.seq === S.sentSeq) busy(false);
          $('ov-ph').hidden = true;
          s.el.hidden = false;
          renderOvCaption();
        } else {
          showLive();
          renderLiveCaption();
        }
        touch();
      }
    } catch (e) {
      setTimeout(() => { if (s.want > s.shown && !s.busy) loadImage(s); }, 1000);
    } finally {
      s.busy = false;
    }
  }

  function showLive() {
    const coded = S.showCoded && IMG.coded.shown > 0;
    IMG.live.el.hidden = coded || IMG.live.shown === 0;
    IMG.coded.el.hidden = !coded;
    $('live-ph').hidden = IMG.live.shown > 0 || IMG.coded.shown > 0;
    $('show-grey').classList.toggle('on', !coded);
    $('show-coded').classList.toggle('on', coded);
  }
  $('show-grey').addEventListener('click', () => { S.showCoded = false; showLive(); renderLiveCaption(); });
  $('show-coded').addEventListener('click', () => { S.showCoded = true; showLive(); renderLiveCaption(); });

  function planned() {
    const p = S.progress;
    return isNum(p.of) ? p.of : (isNum(S.info.slices) ? S.info.slices : null);
  }

  function renderLiveCaption() {
    const s = (S.showCoded && IMG.coded.shown) ? IMG.coded : IMG.live;
    const meta = s.meta;
    const of = planned();
    const z = meta && meta.info && meta.info.depth_um;
    $('live-caption').textContent = !meta ? 'waiting for the first slice…' :
      'after ' + meta.nz + (of ? ' of ' + of : '') + ' slices' +
      (isNum(z) ? ' · to z ' + fmt(z, 1) + ' µm' : '') + (s === IMG.coded ? ' · hue = depth' : '');
    const bits = [];
    if (S.info.mode) bits.push(String(S.info.mode));
    const w = windowText(S.info.window);
    if (w) bits.push('window ' + w);
    $('live-note').textContent = 'The live image keeps the session\'s own settings' +
      (bits.length ? ' (' + bits.join(', ') + ')' : '') + '; the overview\'s controls turn only the overview.';
  }

  function renderOvCaption() {
    const meta = IMG.overview.meta;
    if (!meta) { $('ov-caption').textContent = '–'; return; }
    const what = meta.source === 'view' ? 'turned view' : 'session view';
    $('ov-caption').textContent = what + ' · ' + plural(meta.nz, 'slice') +
      (isNum(meta.render_ms) ? ' · ' + fmt(meta.render_ms, 0) + ' ms' : '');
  }

  // ------------------------------------------------------------------ overview control
  const box = $('ov-box');

  function busy(on) { $('ov-busy').hidden = !on; }
  function showOvMsg(text) {
    const m = $('ov-msg');
    m.textContent = text;
    m.hidden = !text;
    clearTimeout(showOvMsg.t);
    if (text) showOvMsg.t = setTimeout(() => { m.hidden = true; }, 8000);
  }

  function requestView() {
    if (!S.turnable || !S.view) return;
    renderReadout();
    if (S.sendScheduled) return;
    S.sendScheduled = true;
    requestAnimationFrame(sendView);
  }
  function sendView() {
    S.sendScheduled = false;
    if (!wsOpen()) return;
    const v = S.view;
    S.seq += 1;
    S.sentSeq = S.seq;
    S.ws.send(JSON.stringify({ type: 'view', rotate: v.rotate, zoom: v.zoom, mode: v.mode,
                               window: v.window, tf: v.tf, seq: S.seq }));
    busy(true);
  }

  function turn(dax, day) {
    if (!S.turnable || !S.view) return;
    S.view.rotate = [wrap(S.view.rotate[0] + dax), wrap(S.view.rotate[1] + day), S.view.rotate[2]];
    requestView();
  }
  function zoomBy(f) {
    if (!S.turnable || !S.view) return;
    const [lo, hi] = S.limits.zoom || [0.1, 20];
    S.view.zoom = Math.min(hi, Math.max(lo, Math.round(S.view.zoom * f * 1000) / 1000));
    requestView();
  }
  function resetView() {
    if (!S.turnable || !S.viewDefault) return;
    S.view = clone(S.viewDefault);
    renderControls();
    requestView();
  }

  box.addEventListener('pointerdown', (e) => {
    if (!S.turnable || e.button !== 0) return;
    box.setPointerCapture(e.pointerId);
    S.drag = { x: e.clientX, y: e.clientY, id: e.pointerId };
    box.classList.add('dragging');
    box.focus({ preventScroll: true });
    e.preventDefault();
  });
  box.addEventListener('pointermove', (e) => {
    if (!S.drag || e.pointerId !== S.drag.id) return;
    const dx = e.clientX - S.drag.x, dy = e.clientY - S.drag.y;
    S.drag.x = e.clientX; S.drag.y = e.clientY;
    const k = 180 / Math.max(200, box.clientWidth);    // across the whole image: 180°
    turn(dy * k, dx * k);
  });
  function endDrag(e) {
    if (!S.drag || (e && e.pointerId !== S.drag.id)) return;
    S.drag = null;
    box.classList.remove('dragging');
  }
  box.addEventListener('pointerup', endDrag);
  box.addEventListener('pointercancel', endDrag);
  box.addEventListener('lostpointercapture', endDrag);
  box.addEventListener('wheel', (e) => {
    if (!S.turnable) return;
    e.preventDefault();
    zoomBy(Math.exp(-e.deltaY * 0.0015));
  }, { passive: false });
  document.addEventListener('keydown', (e) => {
    const t = e.target;
    if (e.ctrlKey || e.metaKey || e.altKey || !S.turnable) return;
    if (t && (t.tagName === 'INPUT' || t.tagName === 'SELECT' || t.tagName === 'TEXTAREA')) return;
    let done = true;
    switch (e.key) {
      case 'ArrowLeft': turn(0, -5); break;
      case 'ArrowRight': turn(0, 5); break;
      case 'ArrowUp': turn(-5, 0); break;
      case 'ArrowDown': turn(5, 0); break;
      case '+': case '=': zoomBy(1.1); break;
      case '-': case '_': zoomBy(1 / 1.1); break;
      case 'r': case 'R': resetView(); break;
      default: done = false;
    }
    if (done) e.preventDefault();
  });

  $('c-mode').addEventListener('change', (e) => {
    if (!S.view) return;
    S.view.mode = e.target.value;
    renderControls();
    requestView();
  });
  function windowChanged() {
    const lo = $('c-lo'), hi = $('c-hi');
    const a = lo.value.trim(), b = hi.value.trim();
    lo.classList.remove('bad'); hi.classList.remove('bad');
    if (a === '' && b === '') { S.view.window = null; requestView(); return; }
    const x = Number(a), y = Number(b);
    if (a === '' || !isFinite(x)) { lo.classList.add('bad'); return; }
    if (b === '' || !isFinite(y) || !(x < y)) { hi.classList.add('bad'); return; }
    S.view.window = [x, y];
    requestView();
  }
  $('c-lo').addEventListener('change', windowChanged);
  $('c-hi').addEventListener('change', windowChanged);
  $('c-tf').addEventListener('change', (e) => {
    const t = e.target.value.trim();
    S.view.tf = t || null;
    requestView();
  });
  $('c-reset').addEventListener('click', resetView);
  $('ov-controls').addEventListener('submit', (e) => e.preventDefault());

  function renderControls() {
    const ctl = $('ov-controls');
    ctl.hidden = !S.turnable;
    box.classList.toggle('drag', S.turnable);
    $('ov-hint').hidden = !S.turnable;
    $('ov-note').textContent = S.turnable
      ? 'Drag to turn (left–right about y, up–down about x), wheel to zoom, arrow keys 5°, +/− zoom, r reset.'
      : 'This overview is the session\'s own render (its view is fixed here).';
    if (!S.view) return;
    const sel = $('c-mode');
    const modes = S.modes.length ? S.modes : [S.view.mode];
    if (sel.options.length !== modes.length || [...sel.options].some((o, i) => o.value !== modes[i])) {
      sel.textContent = '';
      for (const m of modes) sel.appendChild(el('option', { value: m }, m));
    }
    sel.value = S.view.mode;
    const alpha = S.view.mode === 'alpha';
    const lo = $('c-lo'), hi = $('c-hi'), tf = $('c-tf');
    lo.disabled = hi.disabled = alpha;
    tf.disabled = !alpha;
    if (document.activeElement !== lo && document.activeElement !== hi) {
      const w = S.view.window;
      lo.value = Array.isArray(w) ? String(w[0]) : '';
      hi.value = Array.isArray(w) ? String(w[1]) : '';
    }
    if (document.activeElement !== tf) tf.value = S.view.tf || '';
  }

  function renderReadout() {
    const v = S.view;
    if (!v) { $('ov-readout').textContent = '–'; return; }
    $('ov-readout').textContent = 'rotate ' + v.rotate.map((a) => fmt(a, 0) + '°').join(' ') +
      ' · zoom ' + fmt(v.zoom, 2) + '× · ' + v.mode + (windowText(v.window) ? ' ' + windowText(v.window) : '');
  }

  // ------------------------------------------------------------------ progress
  function faultText(f) {
    if (f == null) return '';
    if (typeof f !== 'object') return String(f);
    const parts = [];
    if (f.device && f.device !== 'imager') parts.push(f.device);
    if (f.kind) parts.push(f.kind);
    let s = parts.join(':') || JSON.stringify(f).slice(0, 60);
    if (f.action) s += ' (' + f.action + ')';
    if (isNum(f.frame)) s += ' @' + f.frame;
    return s;
  }
  function warningCount() {
    let n = 0;
    for (const r of S.rows.values()) n += (r.warnings || []).length;
    return n;
  }
  function renderProgress() {
    const p = S.progress;
    const of = planned();
    const k = isNum(p.slice) ? p.slice : null;
    $('p-slice').textContent = k == null ? '–' : String(k);
    $('p-of').textContent = of == null ? '–' : String(of);
    $('p-depth').textContent = fmt(p.depth_um, 1);
    const pct = k != null && of ? Math.max(0, Math.min(100, 100 * k / of)) : 0;
    $('p-fill').style.width = pct.toFixed(1) + '%';
    $('p-pct').textContent = of ? pct.toFixed(0) + '%' : '';
    $('p-bar').setAttribute('aria-valuenow', pct.toFixed(0));
    let state = p.state || (S.report ? 'done' : (k ? 'acquiring' : 'waiting'));
    const st = $('state');
    const known = ['acquiring', 'done', 'error'].includes(state);
    st.className = 'pill state-' + (known ? state : 'other');
    st.textContent = state;
    document.body.dataset.state = state;
    $('p-bar').className = 'bar' + (state === 'done' ? ' done' : state === 'error' ? ' error' : '');
    $('p-relay').textContent = p.relay == null ? '–' : String(p.relay);
    const faults = Array.isArray(p.faults) ? p.faults : [];
    const nf = Array.isArray(p.faults) ? faults.length : (isNum(p.faults) ? p.faults : 0);
    const pf = $('p-faults');
    pf.textContent = String(nf);
    pf.classList.toggle('bad', nf > 0);
    const pr = $('p-retries');
    pr.textContent = isNum(p.retries) ? String(p.retries) : '0';
    pr.classList.toggle('bad', isNum(p.retries) && p.retries > 0);
    const nw = warningCount();
    const pw = $('p-warnings');
    pw.textContent = String(nw);
    pw.classList.toggle('bad', nw > 0);
    const fl = $('p-faultlist');
    fl.textContent = '';
    if (faults.length) fl.appendChild(el('span', null, 'faults: ' + faults.slice(-6).map(faultText).join(', ') + (faults.length > 6 ? ' …' : '')));
    if (p.error) {
      const e = p.error;
      fl.appendChild(el('span', { class: 'err' }, 'error: ' + (typeof e === 'object' ? (e.type ? e.type + ': ' : '') + (e.message || JSON.stringify(e)) : e)));
    }
    renderLiveCaption();
  }

  // ------------------------------------------------------------------ quality
  const METRICS = [
    { key: 'shift_um', title: 'shift (µm)', get: (r) => Array.isArray(r.shift_um) && isNum(r.shift_um[0]) && isNum(r.shift_um[1]) ? Math.hypot(r.shift_um[0], r.shift_um[1]) : null, warn: /motion|shift|drift|move/i, scale: 1, zero: true },
    { key: 'focus', title: 'focus', get: (r) => isNum(r.focus) ? r.focus : null, warn: /focus|blur|sharp/i, scale: 1 },
    { key: 'snr', title: 'SNR', get: (r) => isNum(r.snr) ? r.snr : null, warn: /snr|noise/i, scale: 1, zero: true },
    { key: 'saturated', title: 'saturated (%)', get: (r) => isNum(r.saturated) ? 100 * r.saturated : null, warn: /satur|clip/i, scale: 100, zero: true },
    { key: 'mean', title: 'mean signal', get: (r) => isNum(r.mean) ? r.mean : null, warn: /mean|signal|dark|dim|bright|attenu/i, scale: 1, zero: true },
  ];

  function thresholds(m) {
    const t = S.info.thresholds || {};
    const out = [];
    const add = (v, kind) => { if (isNum(v)) out.push({ v: v * m.scale, kind }); };
    const spec = t[m.key] !== undefined ? t[m.key] : t[m.key.replace('_um', '')];
    if (isNum(spec)) add(spec, '');
    else if (spec && typeof spec === 'object') { add(spec.min, 'min'); add(spec.max, 'max'); }
    add(t[m.key + '_min'], 'min');
    add(t[m.key + '_max'], 'max');
    const bare = m.key.replace('_um', '');
    for (const k of new Set([m.key, bare])) {          // lscem.quality.Thresholds names
      add(t['min_' + k], 'min');
      add(t['max_' + k], 'max');
    }
    return out;
  }
  function warnsFor(r, m) {
    return (r.warnings || []).filter((w) => m.warn.test(String((w && w.kind) || '') + ' ' + String((w && w.metric) || '')));
  }
  function ticks(lo, hi, n) {
    const span = hi - lo;
    if (!(span > 0)) return [{ v: lo, t: fmtSig(lo) }];
    const step0 = span / n, mag = Math.pow(10, Math.floor(Math.log10(step0)));
    const step = [1, 2, 2.5, 5, 10].map((f) => f * mag).find((s) => s >= step0) || step0;
    const dec = Math.max(0, Math.min(6, -Math.floor(Math.log10(step) + 1e-9) + (step / mag === 2.5 ? 1 : 0)));
    const out = [];
    for (let k = Math.ceil(lo / step - 1e-9); k * step <= hi + 1e-9 * span; k++) {
      const v = k * step;
      out.push({ v, t: Math.abs(v) >= 1e5 ? v.toExponential(0) : v.toFixed(dec) });
    }
    return out;
  }

  function drawPlot(m, rows, xr, W, H) {
    const L = 36, R = 6, T = 5, B = 15;
    const svg = sv('svg', { viewBox: `0 0 ${W} ${H}`, role: 'img', 'aria-label': m.title + ' against depth' });
    const pts = rows.map((r) => ({ r, x: r.depth_um, y: m.get(r), w: warnsFor(r, m) })).filter((p) => isNum(p.x));
    const vals = pts.map((p) => p.y).filter(isNum);
    const thr = thresholds(m);
    let lo = Math.min(...vals, ...thr.map((t) => t.v)), hi = Math.max(...vals, ...thr.map((t) => t.v));
    if (!isFinite(lo)) { lo = 0; hi = 1; }
    if (m.zero && lo > 0) lo = 0;
    if (hi - lo < 1e-9) { hi = lo + (Math.abs(lo) || 1) * 0.5; lo = lo - (Math.abs(lo) || 1) * 0.5; if (m.zero && lo < 0 && vals.every((v) => v >= 0)) lo = 0; }
    hi += (hi - lo) * 0.08;
    const [x0, x1] = xr;
    const X = (x) => L + (W - L - R) * (x - x0) / (x1 - x0);
    const Y = (y) => T + (H - T - B) * (1 - (y - lo) / (hi - lo));
    for (const t of ticks(lo, hi, H > 90 ? 3 : 2)) {
      svg.appendChild(sv('line', { class: 'grid', x1: L, x2: W - R, y1: Y(t.v), y2: Y(t.v) }));
      svg.appendChild(sv('text', { class: 'tick', x: L - 3, y: Y(t.v) + 3, 'text-anchor': 'end' }, t.t));
    }
    for (const t of ticks(x0, x1, Math.max(2, Math.floor(W / 70)))) {
      svg.appendChild(sv('text', { class: 'tick', x: X(t.v), y: H - 3, 'text-anchor': 'middle' }, t.t));
    }
    svg.appendChild(sv('line', { class: 'axis', x1: L, x2: L, y1: T, y2: H - B }));
    svg.appendChild(sv('line', { class: 'axis', x1: L, x2: W - R, y1: H - B, y2: H - B }));
    for (const p of pts) {
      if ((p.r.warnings || []).length) svg.appendChild(sv('line', { class: 'band', x1: X(p.x), x2: X(p.x), y1: T, y2: H - B }));
    }
    const labels = [];
    for (const t of thr) {
      svg.appendChild(sv('line', { class: 'thr', x1: L, x2: W - R, y1: Y(t.v), y2: Y(t.v) }));
      const below = Y(t.v) < T + 12;
      labels.push(sv('text', { class: 'thr-label', x: L + 4, y: below ? Y(t.v) + 10 : Y(t.v) - 3 }, (t.kind ? t.kind + ' ' : '') + fmtSig(t.v)));
    }
    let d = '', pen = false;
    for (const p of pts) {
      if (!isNum(p.y)) { pen = false; continue; }
      d += (pen ? 'L' : 'M') + X(p.x).toFixed(1) + ' ' + Y(p.y).toFixed(1);
      pen = true;
    }
    if (d) svg.appendChild(sv('path', { class: 'series', d }));
    for (const p of pts) {
      if (!isNum(p.y)) continue;
      const c = sv('circle', { class: 'dot' + (p.w.length ? ' warn' : ''), cx: X(p.x), cy: Y(p.y), r: p.w.length ? 3.6 : 2.1 });
      c.appendChild(sv('title', null, 'slice ' + (p.r.index + 1) + ', z ' + fmt(p.x, 1) + ' µm: ' + fmtSig(p.y) +
                       (p.w.length ? '\n' + p.w.map((w) => w.message || w.kind).join('\n') : '')));
      svg.appendChild(c);
    }
    for (const l of labels) svg.appendChild(l);
    if (!vals.length) svg.appendChild(sv('text', { class: 'empty', x: (L + W) / 2, y: H / 2, 'text-anchor': 'middle' }, 'no data yet'));
    return { svg, last: pts.length ? pts[pts.length - 1] : null };
  }

  function depthRange(rows) {
    const zs = rows.map((r) => r.depth_um).filter(isNum);
    let x0 = zs.length ? Math.min(...zs) : 0;
    let x1 = zs.length ? Math.max(...zs) : 1;
    const n = planned(), step = S.info.step_um;
    if (isNum(n) && isNum(step)) x1 = Math.max(x1, x0 + (n - 1) * step);
    if (!(x1 > x0)) x1 = x0 + 1;
    return [x0, x1];
  }

  function renderQuality() {
    const rows = [...S.rows.values()].sort((a, b) => a.index - b.index);
    const host = $('plots');
    host.textContent = '';
    host.dataset.rows = String(rows.length);
    const xr = depthRange(rows);
    for (const m of METRICS) {
      const box = el('div', { class: 'plot', 'data-metric': m.key });
      const head = el('div', { class: 'ph' });
      head.appendChild(el('span', { class: 'pt' }, m.title));
      const v = el('span', { class: 'pv' }, '–');
      head.appendChild(v);
      box.appendChild(head);
      const area = el('div', { class: 'area' });
      box.appendChild(area);
      host.appendChild(box);
      const W = Math.max(120, area.clientWidth), H = Math.max(44, area.clientHeight);
      const { svg, last } = drawPlot(m, rows, xr, W, H);
      svg.setAttribute('width', W);
      svg.setAttribute('height', H);
      area.appendChild(svg);
      if (last && isNum(last.y)) {
        v.textContent = fmtSig(last.y);
        const over = thresholds(m).filter((t) => (t.kind === 'max' && last.y > t.v) || (t.kind === 'min' && last.y < t.v));
        if (over.length) { v.classList.add('over'); v.title = 'beyond the ' + over[0].kind + ' ' + fmtSig(over[0].v); }
      }
      if (last && last.w.length) v.classList.add('bad');
    }
    const warned = [];
    for (const r of rows) for (const w of r.warnings || []) warned.push({ r, w });
    const list = $('warnings');
    list.textContent = '';
    list.dataset.count = String(warned.length);
    if (!warned.length) { list.appendChild(el('p', { class: 'none' }, 'no warnings')); return; }
    const ul = el('ul');
    for (const { r, w } of warned.reverse().slice(0, 200)) {
      const li = el('li');
      li.appendChild(el('span', { class: 'wk' }, String((w && w.kind) || 'warning')));
      li.appendChild(el('span', { class: 'wz' }, 'slice ' + (r.index + 1) + ' · z ' + fmt(r.depth_um, 1) + ' µm'));
      li.appendChild(document.createTextNode(String((w && w.message) || '')));
      ul.appendChild(li);
    }
    list.appendChild(ul);
  }

  // ------------------------------------------------------------------ info and report
  function valueText(v) {
    if (v == null) return '–';
    if (Array.isArray(v)) return v.map((x) => (typeof x === 'object' ? JSON.stringify(x) : (isNum(x) ? fmtSig(x) : String(x)))).join(', ');
    if (typeof v === 'object') return JSON.stringify(v);
    if (isNum(v)) return String(Math.round(v * 1e6) / 1e6);
    return String(v);
  }
  function renderInfo() {
    const dl = $('info');
    dl.textContent = '';
    for (const k of Object.keys(S.info)) {
      if (k === 'thresholds' || k === 'overview_view' || k === 'modes') continue;
      dl.appendChild(el('dt', null, k.replace(/_um$/, ' (µm)').replace(/_s$/, ' (s)').replace(/_/g, ' ')));
      dl.appendChild(el('dd', null, valueText(S.info[k])));
    }
    const thr = S.info.thresholds;
    if (thr && typeof thr === 'object') {
      const parts = [];
      for (const k of Object.keys(thr)) {
        const t = thr[k];
        if (isNum(t)) parts.push(k.replace(/^max_(.*)$/, '$1 ≤').replace(/^min_(.*)$/, '$1 ≥') + ' ' + fmtSig(t));
        else if (t && typeof t === 'object') {
          if (isNum(t.min)) parts.push(k + ' ≥ ' + fmtSig(t.min));
          if (isNum(t.max)) parts.push(k + ' ≤ ' + fmtSig(t.max));
        }
      }
      if (parts.length) { dl.appendChild(el('dt', null, 'thresholds')); dl.appendChild(el('dd', null, parts.join(', '))); }
    }
  }

  function tile(k, v, d, cls) {
    const t = el('div', { class: 's' + (cls ? ' ' + cls : '') });
    t.appendChild(el('div', { class: 'k' }, k));
    t.appendChild(el('div', { class: 'v' }, v));
    if (d) t.appendChild(el('div', { class: 'd' }, d));
    return t;
  }
  function renderReport() {
    const r = S.report;
    const card = $('report-card');
    document.body.dataset.report = r ? '1' : '';
    if (!r || typeof r !== 'object') { card.hidden = true; $('p-report').hidden = true; return; }
    card.hidden = false;
    const sum = $('report-summary');
    sum.textContent = '';
    const t = r.totals || {};
    const complete = t.complete;
    sum.appendChild(tile('slices', isNum(t.slices) ? t.slices + (isNum(t.requested) ? ' / ' + t.requested : '') : '–',
      complete === true ? 'complete' : complete === false ? 'incomplete' : (isNum(t.recorded) ? t.recorded + ' recorded' : ''),
      complete === true ? 'good' : complete === false ? 'bad' : ''));
    sum.appendChild(tile('rate', isNum(t.slices_per_s) ? fmt(t.slices_per_s, 2) + ' slices/s' : '–',
      [isNum(t.mean_period_s) ? 'period ' + fmt(t.mean_period_s, 2) + ' s' : '', isNum(t.capture_wall_s) ? 'capture ' + fmt(t.capture_wall_s, 1) + ' s' : ''].filter(Boolean).join(' · ')));
    const faults = Array.isArray(r.faults) ? r.faults : [];
    const byKind = {};
    for (const f of faults) { const k = faultText({ kind: f && f.kind, device: f && f.device }); byKind[k] = (byKind[k] || 0) + 1; }
    sum.appendChild(tile('faults', String(faults.length), Object.keys(byKind).map((k) => k + ' ×' + byKind[k]).join(', '), faults.length ? 'bad' : 'good'));
    let nw = warningCount();
    const q = r.quality;
    if (q && typeof q === 'object' && Array.isArray(q.warnings)) nw = Math.max(nw, q.warnings.length);
    else if (q && q.warnings && typeof q.warnings === 'object') {      // {kind: {count, slices}}
      let c = 0;
      for (const v of Object.values(q.warnings)) if (v && isNum(v.count)) c += v.count;
      nw = Math.max(nw, c);
    }
    sum.appendChild(tile('warnings', String(nw), nw ? 'see the quality panel' : '', nw ? 'bad' : 'good'));
    const errs = [];
    for (const key of ['error', 'render_error']) {
      const e = r[key];
      if (e) errs.push((key === 'render_error' ? 'render: ' : '') + (typeof e === 'object' ? (e.type ? e.type + ': ' : '') + (e.message || '') : String(e)));
    }
    const lost = Array.isArray(r.lost) ? r.lost : [];
    for (const l of lost) errs.push('gave up ' + (l.output || '?') + ': ' + (l.reason || ''));
    sum.appendChild(tile('errors', errs.length ? String(errs.length) : 'none', errs.join(' · '), errs.length ? 'bad' : 'good'));
    const rd = r.renders;
    if (rd && typeof rd === 'object') {
      sum.appendChild(tile('renders', isNum(rd.updates) ? String(rd.updates) : '–',
        (isNum(rd.coalesced_updates) ? rd.coalesced_updates + ' coalesced' : '') +
        (rd.latency_ms && isNum(rd.latency_ms.median) ? ' · latency ' + fmt(rd.latency_ms.median, 0) + ' ms' : '')));
    }
    const outs = r.outputs;
    if (outs && typeof outs === 'object' && Object.keys(outs).length) {
      const names = Array.isArray(outs) ? outs.map(valueText) : Object.keys(outs).map((k) => {
        const v = outs[k];
        return typeof v === 'string' ? v : k;
      });
      sum.appendChild(tile('outputs', plural(names.length, 'file'), names.join(' · '), 'wide'));
    }
    const line = $('p-report');
    line.textContent = '';
    line.appendChild(el('span', { class: 'label' }, 'report'));
    const bit = (text, cls) => { line.appendChild(el('span', cls ? { class: cls } : null, text)); line.appendChild(document.createTextNode(' · ')); };
    bit(isNum(t.slices) ? t.slices + (isNum(t.requested) ? '/' + t.requested : '') + ' slices' + (complete === true ? ' complete' : complete === false ? ' (incomplete)' : '') : 'slices –',
        complete === false ? 'bad' : 'good');
    if (isNum(t.slices_per_s)) bit(fmt(t.slices_per_s, 2) + ' slices/s');
    bit(plural(faults.length, 'fault'), faults.length ? 'bad' : '');
    bit(plural(nw, 'warning'), nw ? 'bad' : '');
    line.appendChild(el('span', { class: errs.length ? 'bad' : 'good' }, errs.length ? plural(errs.length, 'error') : 'no errors'));
    line.appendChild(el('a', { href: '#report-card' }, 'full report ↓'));
    line.hidden = false;
    $('report-caption').textContent = [r.started ? 'started ' + r.started : '', r.ended ? 'ended ' + r.ended : ''].filter(Boolean).join(' · ');
    let text = JSON.stringify(r, null, 2);
    if (text.length > 2e6) text = text.slice(0, 2e6) + '\n… (cut)';
    $('report-json').textContent = text;
  }

  function renderFoot() {
    $('foot-left').textContent = 'lscem live · ' + location.host;
    $('foot-right').textContent = (S.updated ? 'updated ' + clock(S.updated) : '') +
      (isNum(S.latencyMs) ? ' · round trip ' + S.latencyMs + ' ms' : '');
  }

  let resizeTimer = null;
  if (window.ResizeObserver) {
    new ResizeObserver(() => { clearTimeout(resizeTimer); resizeTimer = setTimeout(renderQuality, 80); }).observe($('plots'));
  }

  renderControls();
  renderReadout();
  renderQuality();
  renderFoot();
  connect();
})();
