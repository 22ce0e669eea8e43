"""Per-episode comparison of the four retrained models (the same 100 episode seeds each)."""
import json, math, os
D = os.path.dirname(os.path.abspath(__file__))
ok = {}
for w in ("old", "new"):
    for s in (21, 22):
        d = json.load(open(f"{D}/eval-antenna-{w}-s{s}-ours-s7100.json"))
        ok[w, s] = [e["success"] for e in d["per_episode"]]
        seeds = [e["seed"] for e in d["per_episode"]]
        ok.setdefault("seeds", seeds)
        assert ok["seeds"] == seeds, "episode seeds differ"
def wilson(k, n, z=1.96):
    p = k / n; c = p + z * z / (2 * n); h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (c - h) / (1 + z * z / n), (c + h) / (1 + z * z / n)
out = {}
for w in ("old", "new"):
    k = sum(ok[w, 21]) + sum(ok[w, 22])
    out[w] = {"success_pooled": k / 200, "wilson95": wilson(k, 200)}
for s in (21, 22):
    a, b = ok["old", s], ok["new", s]
    out[f"seed{s}"] = {"old_only": sum(x and not y for x, y in zip(a, b)),
                       "new_only": sum(y and not x for x, y in zip(a, b)),
                       "both": sum(x and y for x, y in zip(a, b))}
print(json.dumps(out, indent=1))
json.dump(out, open(f"{D}/paired.json", "w"), indent=1)
