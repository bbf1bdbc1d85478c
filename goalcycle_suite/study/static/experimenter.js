// The experimenter's page: participants, progress, per-trial results, recordings, and
// how the worlds step (lateness, schedule restarts, each world's largest gap).
// One way in: the page is opened at /experimenter?token=TOKEN and reads its token from
// that address (the API also takes "Authorization: Bearer TOKEN", for scripts).
const token = new URLSearchParams(location.search).get("token") || "";
const q = `token=${encodeURIComponent(token)}`;
const ms = (v, digits = 1) => (v === undefined || v === null ? "" : `${Number(v).toFixed(digits)} ms`);

function cell(row, value) {
  const td = document.createElement("td");
  if (value instanceof Node) td.appendChild(value); else td.textContent = value ?? "";
  row.appendChild(td);
  return td;
}

async function get(path) {
  const r = await fetch(`${path}?${q}`);
  if (!r.ok) throw new Error(`${path}: HTTP ${r.status}`);
  return r.json();
}

async function refresh() {
  let data, stats;
  try {
    [data, stats] = await Promise.all([get("/api/experimenter/participants"),
                                       get("/api/experimenter/stats")]);
  } catch (error) {
    document.getElementById("stats").textContent = `Cannot read the study: ${error.message}`;
    return;
  }
  document.getElementById("study").textContent = data.study;
  const l = stats.lateness, places = stats.places;
  document.getElementById("stats").textContent =
    `${stats.connections} connected, ${stats.playing} playing, ${places.used} of ` +
    `${places.capacity} places taken, ${places.waiting} waiting; ${l.steps} steps stepped` +
    (l.p99_ms !== undefined ? `, step lateness p50 ${l.p50_ms.toFixed(2)} ms, ` +
      `p99 ${l.p99_ms.toFixed(2)} ms, max ${l.max_ms.toFixed(1)} ms` : "") +
    `; ${l.restarts} schedule restarts; largest gap between two steps ${ms(l.max_gap_ms)}`;
  const stalled = document.getElementById("stalled");
  stalled.hidden = !(l.restarts > 0 || l.max_gap_ms > 200);
  stalled.textContent = stalled.hidden ? "" : `A world stalled: ${l.restarts} schedule ` +
    `restarts, largest gap ${ms(l.max_gap_ms)} (33 ms is on time). See each trial's gap below.`;
  const people = document.querySelector("#participants tbody");
  const trials = document.querySelector("#trials tbody");
  people.replaceChildren(); trials.replaceChildren();
  for (const p of data.participants) {
    const row = people.insertRow();
    row.dataset.participant = p.participant;
    cell(row, p.participant); cell(row, p.connected ? "yes" : "no");
    cell(row, `${p.done} / ${p.count}`);
    cell(row, p.current ? `${p.current.trial}, step ${p.current.step}` : "");
    cell(row, p.current ? ms(p.current.max_gap_ms) : "").className = "gap";
    cell(row, p.current ? p.current.restarts : "").className = "restarts";
    cell(row, p.created);
    for (const t of p.trials) {
      const r = trials.insertRow();
      cell(r, p.participant); cell(r, t.index + 1); cell(r, t.trial); cell(r, t.world);
      cell(r, t.coplayer); cell(r, t.dropout);
      cell(r, t.status + (t.recovered ? " (recovered after a crash)" : ""));
      cell(r, t.score);
      cell(r, t.goals_entered); cell(r, t.coplayer_score); cell(r, t.steps);
      cell(r, ms(t.max_gap_ms)); cell(r, t.restarts);
      if (t.download) {
        const a = document.createElement("a");
        a.href = `${t.download}?${q}`; a.textContent = t.file;
        cell(r, a);
      } else cell(r, "");
    }
  }
  window.experimenter = { data, stats, refreshed: (window.experimenter?.refreshed || 0) + 1 };
}

refresh();
setInterval(refresh, 2000);
