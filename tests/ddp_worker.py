"""Run by tests/test_teacher.py under torchrun: a few DDP iterations on a tiny synthetic bank."""

import hashlib
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402

from _clips import standing_wave_clip  # noqa: E402
from physhmr.training.config import load_config  # noqa: E402
from physhmr.training.reference import ReferenceBank  # noqa: E402
from physhmr.training.runner import TeacherRunner  # noqa: E402


def main(out_dir: str) -> None:
    bank = ReferenceBank.from_clips([standing_wave_clip(T=40)])
    cfg = load_config(overrides={"env": {"num_envs": 4, "nthread": 1}, "ppo": {"horizon": 4, "critic_warmup_iters": 1,
                                 "actor_hidden": [32], "critic_hidden": [32]},
                                 "run": {"out_dir": out_dir, "max_iters": 3, "total_steps": 10 ** 9}})
    r = TeacherRunner(cfg, bank=bank, quiet=True)
    r.train()
    flat = torch.cat([p.detach().reshape(-1) for p in r.model.parameters()] + [r.model.obs_norm.mean.float()])
    digest = hashlib.sha256(flat.numpy().tobytes()).hexdigest()
    Path(out_dir, f"rank{dist.get_rank()}.sha").write_text(digest)
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1])
    # Leave without the interpreter's teardown: under load, a native thread pool torn down in the
    # wrong order at exit aborted one rank ("terminate called without an active exception") after its
    # work was done and written (seen once in session 4's CI); the test checks the written digests.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
