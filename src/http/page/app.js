// The operator's page: polls /api/status, lists /api/results, draws
// /api/trends as inline SVG, and shows one result at #/result/<key>.
"use strict";

// Lengths of the fit (mm) as µm. A parameter's value goes through its
// unit as the API gives it ({symbol, shown, scale}: Parameter::unit), never
// through a table of this page's own.
const um = v => (v === null || v === undefined) ? "–" : (v * 1000).toPrecision(4);
const MM = {symbol: "mm", shown: "µm", scale: 1000};
const shown = (v, u) => (v === null || v === undefined || !isFinite(v)) ? "–" : (v * u.scale).toPrecision(4);
const withUnit = (v, u) => shown(v, u) + (u.shown && shown(v, u) !== "–" ? " " + u.shown : "");
const heading = u => u.shown ? ` (${u.shown})` : "";
const esc = s => String(s).replace(/[&<>"']/g, c => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
const $ = id => document.getElementById(id);

async function json(url) {
  const r = await fetch(url, {credentials: "same-origin"});
  if (!r.ok) {
    // 410: a result [retention] deleted; the sentence says so on its own.
    const text = (await r.text()).trim();
    throw Object.assign(new Error(r.status === 410 ? text : url + ": " + r.status + " " + text), {status: r.status});
  }
  return r.json();
}

let trendParts = 100;
let lastSeen = null;

async function refreshStatus() {
  try {
    const s = await json("/api/status");
    trendParts = s.trend_parts;
    $("instrument").textContent = s.instrument;
    $("state").textContent = s.state;
    $("state").className = "badge " + s.state;
    $("status-line").textContent = s.status;
    const p = s.progress;
    if (p.state === "acquiring") {
      $("progress-text").textContent = `grid ${p.grid_id}: ${p.points}/${p.lattice_points} points`;
      $("progress-bar").style.width = (100 * p.coverage).toFixed(1) + "%";
    } else {
      $("progress-text").textContent = p.state === "idle" ? `idle after grid ${p.last_grid_id}` : p.state;
      $("progress-bar").style.width = p.state === "idle" ? "100%" : "0";
    }
    $("counts").textContent = `${s.grids_closed} / ${s.results}`;
    const sinks = Object.entries(s.sinks).map(([n, v]) => `${n}: ${v.state}, ${v.queued} queued`);
    $("sinks").textContent = sinks.length ? sinks.join("; ") : "none";
    const seen = s.last_result ? s.last_result.dir : null;
    if (seen !== lastSeen) { lastSeen = seen; await refreshLists(); }
  } catch (e) {
    $("status-line").textContent = "cannot reach the daemon: " + e.message;
  }
}

async function refreshLists() {
  const [res, tr] = await Promise.all([json("/api/results?last=20"), json("/api/trends?last=" + trendParts)]);
  const rows = res.results.slice().reverse();
  $("results").tBodies[0].innerHTML = rows.map(resultRow).join("");
  for (const tr of $("results").tBodies[0].rows) {
    if (tr.dataset.key !== undefined) tr.onclick = () => { location.hash = "#/result/" + tr.dataset.key; };
  }
  const newest = res.results[res.results.length - 1];
  if (newest) {
    $("last-grid").textContent = newest.grid_id;
    $("last-part").textContent = partText(newest.part);
    $("last-verdict").textContent = newest.verdict;
    $("last-verdict").className = "big " + newest.verdict;
  }
  const retired = res.retired ? ` (${res.retired} retired: files deleted, values kept)` : "";
  $("trend-note").textContent = `last ${trendParts} parts of ${res.total}${retired}; red: limit, band: mean ± 3σ`;
  $("trends").innerHTML = tr.trends.map(chart).join("");
}

// One row of the results table. A retired result (its directory deleted
// by [retention]) is no link: it says its files are gone, so nobody is
// sent to a 404; its values still count in the trends.
function resultRow(r) {
  const cells = `<td>${esc(r.key)}</td><td>${r.grid_id}</td><td title="${esc(r.ended)}">${esc(localTime(r.ended))}</td>` +
    `<td class="${r.verdict}">${r.verdict}${warnBadge(r.warnings)}</td><td>${(100 * r.coverage).toFixed(1)} %</td><td>${um(r.fit_rms)}</td>` +
    `<td class="part">${esc(partText(r.part))}</td>`;
  if (r.retired) return `<tr class="retired" title="[retention] deleted its files; its values still count in the trends">${cells}<td>retired: files deleted</td></tr>`;
  return `<tr class="link" data-key="${esc(r.key)}">${cells}<td class="files">${fileLinks(r.key, r.files)}</td></tr>`;
}

// Links to a result's files (the record, points, scan, QIF, DFQ; the
// figures are in the result view), each under /api/results/<key>/files/.
function fileLinks(key, f) {
  if (!f) return "";
  const base = "/api/results/" + encodeURIComponent(key) + "/files/";
  return [f.result, f.failure, f.points, f.scan, f.qif, f.aqdef].filter(x => x)
    .map(n => `<a href="${base}${encodeURIComponent(n)}" onclick="event.stopPropagation()">${esc(n)}</a>`).join(" ");
}

// An ISO 8601 UTC time in the browser's time zone, with the zone's name
// (the API keeps UTC; the title of the cell shows it).
function localTime(iso) {
  const d = new Date(iso);
  if (isNaN(d)) return iso || "–";
  return d.toLocaleString(undefined, {year: "numeric", month: "2-digit", day: "2-digit", hour: "2-digit", minute: "2-digit", second: "2-digit", timeZoneName: "short"});
}

// The badge of a result with warnings: their number, their sentences as
// its tooltip (the result view lists them).
function warnBadge(ws) {
  if (!ws || !ws.length) return "";
  return ` <span class="warn-badge" title="${esc(ws.map(w => w.message).join("\n"))}">⚠ ${ws.length}</span>`;
}

// A part as people read it: its serial and where it came from.
function partText(p) {
  if (!p) return "–";
  return (p.serial === null ? "no serial" : p.serial) + " (" + p.source + ")";
}

// Round axis ticks between lo and hi (in the shown unit): steps of 1, 2 or
// 5 times a power of ten, three to six of them.
function ticks(lo, hi) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / 4, mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 5, 10].map(k => k * mag).find(k => k >= raw);
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  return out;
}

// A tick as people write it: no more digits than the step needs.
function tickText(v) {
  return Number(v.toPrecision(6)).toString().replace("-", "−");
}

// One trend as an SVG: points over part index, the upper limit (and the
// natural lower limit 0), the mean and the mean ± 3σ band.
function chart(t) {
  const u = t.unit;
  const W = 420, H = 200, L = 48, R = 10, T = 10, B = 24;
  const v = t.points.map(p => p.value);
  const c = t.capability;
  const lo3 = c && c.sigma !== null ? c.mean - 3 * c.sigma : null;
  const hi3 = c && c.sigma !== null ? c.mean + 3 * c.sigma : null;
  // The data and its band set the scale; the limits join it when they are
  // near enough to be read against the data, else they are named at the edge.
  const core = v.concat([lo3, hi3].filter(x => x !== null));
  let ymin = Math.min(...core), ymax = Math.max(...core);
  const span = Math.max(ymax - ymin, Math.abs(ymax) * 1e-3, 1e-9);
  const near = l => l !== null && l >= ymin - 3 * span && l <= ymax + 3 * span;
  const limitOn = near(t.limit), zeroOn = t.limit !== null && near(0);
  if (limitOn) { ymin = Math.min(ymin, t.limit); ymax = Math.max(ymax, t.limit); }
  if (zeroOn) { ymin = Math.min(ymin, 0); }
  if (!(ymax > ymin)) { ymax = ymin + span; }
  const pad = (ymax - ymin) * 0.05; ymin -= pad; ymax += pad;
  const n = v.length;
  const x = i => L + (n <= 1 ? (W - L - R) / 2 : i * (W - L - R) / (n - 1));
  const y = val => T + (ymax - val) * (H - T - B) / (ymax - ymin);
  let s = `<svg class="trend" width="${W}" height="${H}" viewBox="0 0 ${W} ${H}" data-points="${n}">`;
  s += `<rect x="${L}" y="${T}" width="${W - L - R}" height="${H - T - B}" fill="none" stroke="#ccd"/>`;
  if (lo3 !== null) s += `<rect class="band" x="${L}" y="${y(hi3)}" width="${W - L - R}" height="${Math.max(0, y(lo3) - y(hi3))}"/>`;
  if (c) s += `<line class="mean" x1="${L}" x2="${W - R}" y1="${y(c.mean)}" y2="${y(c.mean)}"/>`;
  if (limitOn) {
    s += `<line class="limit" x1="${L}" x2="${W - R}" y1="${y(t.limit)}" y2="${y(t.limit)}"/>`;
    s += `<text x="${W - R - 2}" y="${y(t.limit) - 3}" text-anchor="end">USL ${withUnit(t.limit, u)}</text>`;
  } else if (t.limit !== null) {
    const above = t.limit > ymax;
    s += `<text class="limit" x="${W - R - 2}" y="${above ? T + 10 : H - B - 3}" text-anchor="end">USL ${withUnit(t.limit, u)} ${above ? "above ↑" : "below ↓"}</text>`;
  }
  if (zeroOn) s += `<line class="limit lsl" x1="${L}" x2="${W - R}" y1="${y(0)}" y2="${y(0)}"/>`;
  for (const tick of ticks(ymin * u.scale, ymax * u.scale)) {
    const yy = y(tick / u.scale);
    s += `<line class="tick" x1="${L - 3}" x2="${L}" y1="${yy.toFixed(1)}" y2="${yy.toFixed(1)}"/>`;
    s += `<text class="tick" x="${L - 5}" y="${(yy + 4).toFixed(1)}" text-anchor="end">${tickText(tick)}</text>`;
  }
  s += `<text x="${L}" y="${H - 6}">part 1</text><text x="${W - R}" y="${H - 6}" text-anchor="end">part ${n}</text>`;
  if (n > 1) s += `<polyline class="series" points="${v.map((val, i) => x(i).toFixed(1) + "," + y(val).toFixed(1)).join(" ")}"/>`;
  t.points.forEach((p, i) => {
    const out = t.limit !== null && p.value > t.limit ? " out" : "";
    s += `<circle class="pt${out}" cx="${x(i).toFixed(1)}" cy="${y(p.value).toFixed(1)}" r="3"><title>${esc(p.key)}: ${withUnit(p.value, u)}</title></circle>`;
  });
  s += "</svg>";
  const stats = c ? `n = ${c.n}, mean ${withUnit(c.mean, u)}, σ ${withUnit(c.sigma, u)}` +
    (c.cp !== null ? `, Cp ${c.cp.toFixed(2)}, Cpk ${c.cpk.toFixed(2)}` : "") : "no values";
  const name = `${t.component} ${t.parameter} at ${t.cutoff_mm} mm`;
  return `<figure class="chart" data-series="${esc(name)}"><figcaption><b>${esc(name)}</b>${esc(heading(u))}: ${stats}</figcaption>${s}</figure>`;
}

async function showResult(key) {
  const d = $("detail");
  try {
    const r = await json("/api/results/" + encodeURIComponent(key));
    const f = r.files, base = "/api/results/" + encodeURIComponent(key) + "/files/";
    const link = n => n ? `<a href="${base}${encodeURIComponent(n)}">${esc(n)}</a>` : "";
    let h = `<p><a href="#/">← all results</a></p><h2>Result ${esc(r.key)}: <span class="${r.verdict.status}">${r.verdict.status}</span></h2>`;
    h += `<p>part ${esc(partText(r.part))}</p>`;
    h += `<p>grid ${r.grid_id}, ${esc(localTime(r.started))} – ${esc(localTime(r.ended))}, coverage ${(100 * r.coverage).toFixed(1)} %` +
      (r.fit ? `, fit RMS ${um(r.fit.rms)} µm, form ${um(r.fit.max_abs)} µm` : "") + "</p>";
    if (r.failure) h += `<p class="NOT_EVALUATED">${esc(r.failure)}</p>`;
    if (r.verdict.reason) h += `<p>${esc(r.verdict.reason)}</p>`;
    const ws = r.verdict.warnings || [];
    if (ws.length) {
      h += `<h2>Warnings</h2><ul class="warnings">` + ws.map(w =>
        `<li data-kind="${esc(w.kind)}">${w.cutoff_mm !== undefined ? esc(w.cutoff_mm) + " mm: " : ""}${esc(w.message)}` +
        `${w.invalidates_filter ? " <b>(the filter is invalid at this lattice)</b>" : ""}</li>`).join("") + "</ul>";
    }
    const units = r.units || {};
    if (r.verdict.checks.length) {
      // An areal check is named "<component> <parameter> at <c> mm"; the
      // others (form, fit RMS) are lengths.
      const unitOf = name => { const m = name.match(/^(roughness|waviness) (\w+) at /); return (m && units[m[2]]) || MM; };
      h += `<h2>Checks</h2><table id="checks"><thead><tr><th>check</th><th>measured</th><th>limit</th><th></th></tr></thead><tbody>`;
      h += r.verdict.checks.map(c => `<tr><td>${esc(c.name)}</td><td>${withUnit(c.measured, unitOf(c.name))}</td><td>${withUnit(c.limit, unitOf(c.name))}</td><td class="${c.pass ? "PASS" : "FAIL"}">${c.pass ? "pass" : "FAIL"}</td></tr>`).join("");
      h += "</tbody></table>";
    }
    if (r.filters) {
      // Every parameter with a unit, in the order result.json lists them.
      const first = r.filters.map(fl => fl.roughness || fl.waviness).find(p => p);
      const names = first ? Object.keys(first).filter(n => units[n]) : Object.keys(units);
      const cols = [];
      for (const fl of r.filters) for (const comp of ["roughness", "waviness"]) cols.push([fl, comp]);
      h += `<h2>Parameters</h2><table id="params"><thead><tr><th>parameter</th><th>unit</th>` +
        cols.map(([fl, comp]) => `<th>${comp} ${fl.cutoff_mm} mm</th>`).join("") + `</tr></thead><tbody>`;
      for (const n of names) {
        h += `<tr data-param="${esc(n)}"><td>${esc(n)}</td><td>${esc(units[n].shown || "–")}</td>` +
          cols.map(([fl, comp]) => `<td>${fl[comp] ? shown(fl[comp][n], units[n]) : "–"}</td>`).join("") + "</tr>";
      }
      h += "</tbody></table>";
    }
    h += `<h2>Files</h2><p>${[f.result, f.failure, f.points, f.scan, f.qif, f.aqdef].filter(x => x).map(link).join(" · ")}</p>`;
    if (f.plots && f.plots.length) h += `<div class="figures">${f.plots.map(p => `<figure><img src="${base}${encodeURIComponent(p)}" alt="${esc(p)}"><figcaption>${esc(p)}</figcaption></figure>`).join("")}</div>`;
    d.innerHTML = h;
  } catch (e) {
    const head = e.status === 410 ? `<h2>Result ${esc(key)}: <span class="retired">retired</span></h2>` : "";
    d.innerHTML = `<p><a href="#/">← all results</a></p>${head}<p>${esc(e.message)}</p>`;
  }
}

function route() {
  const m = location.hash.match(/^#\/result\/(.+)$/);
  $("overview").hidden = !!m;
  $("detail").hidden = !m;
  if (m) showResult(decodeURIComponent(m[1]));
}

window.addEventListener("hashchange", route);
route();
refreshStatus();
setInterval(refreshStatus, 1000);
