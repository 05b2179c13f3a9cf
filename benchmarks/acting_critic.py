"""Which critic should the greedy policy act with: θ (the one trained every step) or θ̄1 (its Polyak
average, the Bellman targets' network)? One trained model, the same unseen-object test episodes as
``learn_bingrasp.py``'s test (reset seeds model seed + 2, ...), success, episode length and the
re-grasp rate, for each.

A probe for issue 11: the online runs' 20-episode evaluations swing by ±0.2 from one evaluation to
the next (docs/results.md 1a). If the swings are the critic's step-to-step noise, θ̄1 (an average
over ~1/τ = 200 gradient steps) acts more steadily and scores higher on the same episodes.

    python benchmarks/acting_critic.py --obs-mode rgb_wrist_proprio runs/.../qtopt/model.zip ...
    # with a larger CEM budget at acting time (the model's own: 2 iterations x 64, 6 elites)
    python benchmarks/acting_critic.py --cem-iterations 3 --cem-samples 128 --cem-elites 10 ...
"""

import argparse
from dataclasses import replace

import gymnasium as gym
import torch

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from q2opt.evaluation import acting_through, evaluate, regrasp_after_empty_close, success_rate
from sb3_q2opt import Q2Opt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="+", help="saved Q2Opt models (.zip)")
    parser.add_argument("--env", default="BinGrasp-v1")
    parser.add_argument("--obs-mode", default="rgb_proprio")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--critics", nargs="+", choices=["online", "average"], default=["online", "average"]
    )
    parser.add_argument("--cem-iterations", type=int, help="CEM at acting time (default: model's)")
    parser.add_argument("--cem-samples", type=int)
    parser.add_argument("--cem-elites", type=int)
    args = parser.parse_args()
    cem = {
        k: v
        for k, v in {
            "iterations": args.cem_iterations,
            "samples": args.cem_samples,
            "elites": args.cem_elites,
        }.items()
        if v is not None
    }
    torch.set_num_threads(args.threads)
    env = gym.make(
        args.env, image_size=args.image_size, obs_mode=args.obs_mode, object_split="test"
    )
    print("model | critic | test success | episode length | closed on nothing / re-opened")
    for path in args.models:
        model = Q2Opt.load(path, device="cpu")
        if cem:  # the policy's selector is built from its config: rebuild both
            model.policy.cem_config = replace(model.policy.cem_config, **cem)
            model.policy.selector.cem = model.policy.cem_config.cem(
                model.policy.selector.cem.action_dim, model.policy.binary_action_dims
            )
        for critic in args.critics:
            name = {"online": "θ", "average": "θ̄1"}[critic]
            with acting_through(model, critic):
                eps = evaluate(model, env, args.episodes, seed=(model.seed or 0) + 2)
            empty, regrasp = regrasp_after_empty_close(eps)
            length = sum(len(e) for e in eps) / len(eps)
            print(
                f"{path} | {name} | {success_rate(eps):.2f} | {length:.1f} | "
                f"{empty:.2f} / {regrasp:.2f}",
                flush=True,
            )
    env.close()


if __name__ == "__main__":
    main()
