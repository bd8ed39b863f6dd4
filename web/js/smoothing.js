// TensorBoard's debiased exponential moving average.
//
// A plain EMA starting at 0 drags the first points toward zero; dividing by (1 - w^n), the weight the
// average has accumulated after n finite points, removes that bias, so the smoothed curve starts on the
// data. Non-finite values pass through unchanged and do not enter the average.

export const MAX_WEIGHT = 0.999;

export function debiasedEma(values, weight) {
  const w = Math.min(Math.max(Number(weight) || 0, 0), MAX_WEIGHT);
  const out = new Array(values.length);
  if (w === 0) {
    for (let i = 0; i < values.length; i++) out[i] = values[i];
    return out;
  }
  let last = 0;
  let n = 0;
  for (let i = 0; i < values.length; i++) {
    const y = values[i];
    if (y === null || y === undefined || !Number.isFinite(y)) {
      out[i] = y ?? null;
      continue;
    }
    last = last * w + (1 - w) * y;
    n += 1;
    out[i] = last / (1 - Math.pow(w, n));
  }
  return out;
}
