// SKEL/1 in the browser: the same format edge/frame.py parses (docs/wire-format.md).
//
//   SKEL/1 seq=<int> t=<float s>[ key=value ...]
//   body <id>[ lost]
//   <JointName> <x> <y> <z> <state>
//
// One body is xyz: Float64Array(J*3), metres, Kinect camera space, and state: Uint8Array(J) with
// the codes below; joints a body omits are not tracked (N) at the origin. The viewer is a
// display, so it is lenient where edge.frame is strict: an unknown joint line is skipped, not
// fatal. A missing or bad header still rejects the message (parse returns null).

export const N = 0, I = 1, T = 2, F = 3, E = 4;
export const LETTERS = 'NITFE';
const STATE_OF = { N, I, T, F, E, 0: N, 1: I, 2: T };

/** Joint-name → index maps per topology name, built once from edge/info's topologies. */
export function indexTopologies(topologies) {
  const out = {};
  for (const [name, topo] of Object.entries(topologies || {})) {
    const index = new Map(topo.joints.map((j, i) => [j, i]));
    const bones = topo.bones
      .map(([p, c]) => [index.get(p), index.get(c)])
      .filter(([p, c]) => p !== undefined && c !== undefined);
    out[name] = { name, joints: topo.joints, index, bones };
  }
  return out;
}

/**
 * Parse one SKEL/1 message (string). Returns {seq, t, topo, extra, bodies: [{id, lost, xyz,
 * state}]} or null when the header is missing/invalid or the topology is unknown.
 */
export function parse(text, topologies) {
  const lines = text.split('\n');
  const head = lines[0].trim().split(/\s+/);
  if (head[0] !== 'SKEL/1') return null;
  const extra = {};
  for (const word of head.slice(1)) {
    const eq = word.indexOf('=');
    if (eq <= 0) return null;
    extra[word.slice(0, eq)] = word.slice(eq + 1);
  }
  const seq = Number.parseInt(extra.seq, 10);
  const t = Number.parseFloat(extra.t);
  if (!Number.isFinite(seq) || !Number.isFinite(t)) return null;
  delete extra.seq;
  delete extra.t;
  const topoName = extra.topo || 'kinect_v2';
  const topo = topologies[topoName];
  if (!topo) return null;
  const J = topo.joints.length;
  const bodies = [];
  let body = null;
  for (let k = 1; k < lines.length; k++) {
    const w = lines[k].trim().split(/\s+/);
    if (w.length === 1 && w[0] === '') continue;
    if (w[0] === 'body') {
      const lost = w[2] === 'lost';
      body = lost ? null : { id: w[1], lost: false, xyz: new Float64Array(J * 3),
                             state: new Uint8Array(J) };
      bodies.push(body || { id: w[1], lost: true, xyz: null, state: null });
      continue;
    }
    if (!body || w.length !== 5) continue;
    const j = topo.index.get(w[0]);
    const s = STATE_OF[w[4]];
    if (j === undefined || s === undefined) continue;
    const x = Number(w[1]), y = Number(w[2]), z = Number(w[3]);
    if (!Number.isFinite(x) || !Number.isFinite(y) || !Number.isFinite(z)) continue;
    body.xyz[3 * j] = x;
    body.xyz[3 * j + 1] = y;
    body.xyz[3 * j + 2] = z;
    body.state[j] = s;
  }
  return { seq, t, topo: topoName, extra, bodies };
}

/** Count joints per state letter over the bodies that are not lost: {N, I, T, F, E}. */
export function countStates(bodies) {
  const counts = { N: 0, I: 0, T: 0, F: 0, E: 0 };
  for (const b of bodies) {
    if (b.lost) continue;
    for (const s of b.state) counts[LETTERS[s]]++;
  }
  return counts;
}

/** A regular expression for an MQTT topic filter; group 1 is the first wildcard's level. */
export function topicPattern(filter) {
  const parts = filter.split('/').map((p) => {
    if (p === '+') return '([^/]+)';
    if (p === '#') return '(.*)';
    return p.replace(/[.*+?^${}()|[\]\\]/g, '\\$&');
  });
  return new RegExp('^' + parts.join('/') + '$');
}
