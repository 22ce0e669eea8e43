import json, sys, time
from beliefcert.learning.train import train
env, steps, which, nenv = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
seed = int(sys.argv[5]) if len(sys.argv) > 5 else 0
tag = which if seed == 0 else f"{which}-s{seed}"
t0 = time.time(); c0 = time.process_time()
res = train(env, steps=steps, seed=seed, out=f"/tmp/dqnprof/learn/{env}-{tag}.pt",
            work_dir=f"/tmp/dqnprof/learn/w-{env}-{tag}", eval_every=5000, eval_episodes=20,
            checkpoint_every=0, log_every=5000, n_envs=nenv)
out = {"env": env, "which": which, "steps": res.steps, "wall_s": time.time() - t0,
       "cpu_s": time.process_time() - c0, "evaluations": res.evaluations}
json.dump(out, open(f"/tmp/dqnprof/learn/{env}-{tag}.json", "w"), indent=1)
print(json.dumps(out))
