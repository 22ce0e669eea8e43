import sys, json, numpy as np, torch
import beliefcert as bc
from beliefcert.learning.checkpoint import load_checkpoint
from beliefcert.learning.belief_env import BeliefEnv
torch.set_num_threads(1)
env_name = sys.argv[1]
SUF = sys.argv[2] if len(sys.argv) > 2 else ""
p = bc.make(env_name)
out = {}
for which in ("base", "new"):
    ck = load_checkpoint(f"/tmp/dqnprof/learn/{env_name}-{which}{SUF}.pt", p)
    env = BeliefEnv(p, obs_particles=ck.obs_particles)
    rets, lens, loc = [], [], []
    for i in range(100):
        obs, _ = env.reset(seed=50_000 + i)
        done, ret, n = False, 0.0, 0
        while not done:
            with torch.no_grad():
                a = int(ck.net(torch.from_numpy(obs)).argmax())
            obs, r, term, trunc, _ = env.step(a)
            ret += r; n += 1; done = term or trunc
        rets.append(ret); lens.append(n); loc.append(term)
    out[which] = {"return_mean": float(np.mean(rets)), "return_sem": float(np.std(rets) / 10), "length": float(np.mean(lens)), "localized": float(np.mean(loc))}
print(json.dumps(out, indent=1))
json.dump(out, open(f"/tmp/dqnprof/learn/{env_name}-eval100{SUF}.json", "w"), indent=1)
