// Which metric keys a run has and how the run page groups them.
//
// Runs from different methods log different keys (the trainer's `return`, rsl_rl's `Train/mean_reward`,
// one `reward/<term>` per Table II term, losses...), so nothing here is a fixed list: the page shows every
// key, headline curves first, then one section per key prefix.

// The same order of preference as the server's experiment summary (server/summary.py RETURN_KEYS).
const RETURN_PATTERNS = [
  /^return$/,
  /^mean_return$/,
  /^episode_return$/,
  /^train\/mean_reward$/,
  /^Train\/mean_reward$/,
  /^reward$/,
  /mean_reward$/i,
  /return/i,
];

/** The key that best stands for the mean episode return, or null. */
export function returnKey(keys) {
  for (const re of RETURN_PATTERNS) {
    const k = keys.find((key) => re.test(key) && !isRewardTerm(key));
    if (k) return k;
  }
  return null;
}

function isRewardTerm(key) {
  return /^(reward|rewards|rew|episode_reward)[/_]/i.test(key);
}

const HEADLINE = [
  { match: (k) => /success/i.test(k) && !k.includes("/"), label: "Success rate" },
  { match: (k) => k === "eval/success_rate", label: "Success rate (evaluation)" },
  { match: (k) => /^(lam|lambda|homotopy\/lam(bda)?)$/i.test(k), label: "λ (homotopy)" },
  { match: (k) => /^(episode_length|mean_episode_length|train\/mean_episode_length)$/i.test(k), label: "Episode length" },
];

const LABELS = {
  return: "Mean return",
  "Train/mean_reward": "Mean return",
  success_rate: "Success rate",
  "eval/success_rate": "Success rate (evaluation)",
  lam: "λ (homotopy)",
  lambda: "λ (homotopy)",
  episode_length: "Episode length",
  dt: "Simulation dt (s)",
};

export function labelOf(key) {
  if (LABELS[key]) return LABELS[key];
  return key;
}

/**
 * [{title, keys: [...]}]: "Headline" (return, success rate, λ, episode length), "Reward terms", then one
 * group per prefix before "/" (e.g. "Loss", "Policy"), then the rest as "Other".
 */
export function groupKeys(keys) {
  const sorted = [...new Set(keys)].sort((a, b) => a.localeCompare(b));
  const used = new Set();
  const headline = [];
  const ret = returnKey(sorted);
  if (ret) {
    headline.push(ret);
    used.add(ret);
  }
  for (const rule of HEADLINE) {
    const k = sorted.find((key) => !used.has(key) && rule.match(key));
    if (k) {
      headline.push(k);
      used.add(k);
    }
  }
  const groups = [];
  if (headline.length) groups.push({ title: "Headline", keys: headline });
  const rewards = sorted.filter((k) => !used.has(k) && isRewardTerm(k));
  rewards.forEach((k) => used.add(k));
  if (rewards.length) groups.push({ title: "Reward terms", keys: rewards });
  const byPrefix = new Map();
  const other = [];
  for (const k of sorted) {
    if (used.has(k)) continue;
    const i = k.indexOf("/");
    if (i > 0) {
      const p = k.slice(0, i);
      if (!byPrefix.has(p)) byPrefix.set(p, []);
      byPrefix.get(p).push(k);
    } else other.push(k);
  }
  for (const [p, ks] of byPrefix) {
    const t = p.replace(/_/g, " ");
    groups.push({ title: t[0].toUpperCase() + t.slice(1), keys: ks });
  }
  if (other.length) groups.push({ title: "Other", keys: other });
  return groups;
}

/** Short title for a key inside its group (the group already names the prefix). */
export function shortLabel(key, groupTitle) {
  if (groupTitle === "Headline") return labelOf(key);
  const i = key.indexOf("/");
  return i > 0 ? key.slice(i + 1) : labelOf(key);
}
