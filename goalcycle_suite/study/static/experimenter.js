// The experimenter's page: participants, progress, per-trial results, recordings.
const token = new URLSearchParams(location.search).get("token") || "";
const q = `token=${encodeURIComponent(token)}`;

function cell(row, value) {
  const td = document.createElement("td");
  if (value instanceof Node) td.appendChild(value); else td.textContent = value ?? "";
  row.appendChild(td);
}

async function refresh() {
  const [data, stats] = await Promise.all([
    fetch(`/api/experimenter/participants?${q}`).then((r) => r.json()),
    fetch(`/api/experimenter/stats?${q}`).then((r) => r.json()),
  ]);
  document.getElementById("study").textContent = data.study;
  const l = stats.lateness;
  document.getElementById("stats").textContent =
    `${stats.connections} connected, ${stats.playing} playing; ${l.steps} steps stepped` +
    (l.p99_ms !== undefined ? `, step lateness p50 ${l.p50_ms.toFixed(2)} ms, ` +
      `p99 ${l.p99_ms.toFixed(2)} ms, max ${l.max_ms.toFixed(1)} ms` : "");
  const people = document.querySelector("#participants tbody");
  const trials = document.querySelector("#trials tbody");
  people.replaceChildren(); trials.replaceChildren();
  for (const p of data.participants) {
    const row = people.insertRow();
    cell(row, p.participant); cell(row, p.connected ? "yes" : "no");
    cell(row, `${p.done} / ${p.count}`);
    cell(row, p.current ? `${p.current.trial}, step ${p.current.step}` : "");
    cell(row, p.created);
    for (const t of p.trials) {
      const r = trials.insertRow();
      cell(r, p.participant); cell(r, t.index + 1); cell(r, t.trial); cell(r, t.world);
      cell(r, t.coplayer); cell(r, t.dropout); cell(r, t.status); cell(r, t.score);
      cell(r, t.goals_entered); cell(r, t.coplayer_score); cell(r, t.steps);
      if (t.download) {
        const a = document.createElement("a");
        a.href = `${t.download}?${q}`; a.textContent = t.file;
        cell(r, a);
      } else cell(r, "");
    }
  }
}

refresh();
setInterval(refresh, 2000);
