"""Full-length training with the shipped config, n_envs=16: python train_full.py ENV old|new SEED"""
import json, sys, time
import beliefcert
from beliefcert.learning.train import train, default_config
env, which, seed = sys.argv[1], sys.argv[2], int(sys.argv[3])
tag = f"{env}-{which}-s{seed}"
cfg = default_config(env)
t0 = time.time(); c0 = time.process_time()
res = train(env, seed=seed, out=f"/tmp/dqncheck/{tag}.pt", work_dir=f"/tmp/dqncheck/w-{tag}",
            checkpoint_every=0, n_envs=16)
out = {"env": env, "which": which, "seed": seed, "source": beliefcert.__file__,
       "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__} | {"n_envs": 16, "checkpoint_every": 0},
       "steps": res.steps, "wall_s": time.time() - t0, "cpu_s": time.process_time() - c0,
       "evaluations": res.evaluations}
json.dump(out, open(f"/tmp/dqncheck/{tag}.json", "w"), indent=1, default=str)
print(json.dumps(out, default=str))
