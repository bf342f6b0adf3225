"""Evaluate trained policies in the batched MJX simulator.

  python evaluate.py --workdir runs/insertion [--episodes 100] [--seeds all|0,3]
      [--checkpoint best|latest|STEP] [--table_color white] [--wpm_occlusion 0.06:0.10]
      [--video 4] [--out DIR]
  python evaluate.py --sweep 'runs/*' [--out runs/sweep]
  python evaluate.py --policy scripted --task insertion [--episodes 100] [--cameras none] [--recorder_seed 0]

Writes eval.json, eval.md (per-stage success: mean +- std over seeds, 95% Wilson intervals),
success.png and videos/episode_<i>.mp4 (with the reached stage overlaid) to --out (default
<workdir>/eval/<checkpoint>). Every seed sees the same test episodes (spawns from --eval_seed).
Bad input is one line ``error: ...`` on stderr and exit code 2 (``--debug``: a traceback).
"""

from __future__ import annotations

from absl import app, flags, logging

flags.DEFINE_string("workdir", None, "Training workdir to evaluate (rebuilt from the workdir alone).")
flags.DEFINE_string("sweep", None, "Glob of workdirs to evaluate into one comparison table, e.g. 'runs/*'.")
flags.DEFINE_enum("policy", "learned", ["learned", "scripted"], "learned (from --workdir) or the scripted upper bound.")
flags.DEFINE_string("task", None, "Task (required with --policy scripted; checked against the workdir otherwise).")
flags.DEFINE_integer("episodes", 100, "Test episodes per seed.")
flags.DEFINE_string("seeds", "all", "Seed indices of the run to evaluate: all, or e.g. 0,3.")
flags.DEFINE_string("checkpoint", "best", "best (best validation), latest, or a step number.")
flags.DEFINE_string("table_color", None, "Table colour of the test episodes: default, black, purple or white "
                    "(the paper's shift: a run trained with env.table_color=('black','purple') tested on white).")
flags.DEFINE_string("wpm_occlusion", None, "Square mask on the background image: area fraction LO:HI, e.g. 0.06:0.10.")
flags.DEFINE_integer("video", 0, "Write MP4s of the first N episodes (first evaluated seed).")
flags.DEFINE_string("out", None, "Output directory.")
flags.DEFINE_integer("batch_size", None, "Episodes simulated at once (default: the run config's eval.batch_size).")
flags.DEFINE_integer("eval_seed", None, "Seed of the test-episode spawns (default: the run config's eval.seed).")
flags.DEFINE_string("image", "120x160", "Image size HxW for --policy scripted.")
flags.DEFINE_list("cameras", None, "Cameras: checked against the workdir's; for --policy scripted the cameras "
                  "rendered (none: physics only, no video).")
flags.DEFINE_string("execution", None, "How predicted chunks become actions: ensemble, ensemble:K (temporal "
                    "ensembling, weights exp(-K i)) or chunk:N (execute N actions, then query again; chunk:1 "
                    "queries every step). Default: the run config's eval.execution. An override writes to "
                    "<workdir>/eval/<checkpoint>_<ensembleK|chunkN> unless --out is given.")
flags.DEFINE_integer("episode_length", None, "Control steps per test episode (default: the run's, else the task's).")
flags.DEFINE_integer("recorder_seed", None, "--policy scripted: run the recorder's attempts of this seed "
                     "(wavelet_jax.data.record) instead of the --eval_seed test episodes.")
flags.DEFINE_enum("physics_impl", "jax", ["jax", "warp"], "MJX's implementation of the physics: jax (any "
                  "machine) or warp (MuJoCo Warp's kernels, for NVIDIA GPUs; needs warp-lang: pip install -e "
                  "'.[warp]').")
flags.DEFINE_bool("debug", False, "A traceback for input errors too (printed as one line otherwise).")
FLAGS = flags.FLAGS


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if not flags.FLAGS["verbosity"].present:  # orbax's per-save INFO lines would bury the progress bar
        logging.set_verbosity(logging.WARNING)
    from wavelet_jax.cli import UserError, parse_hw, report
    from wavelet_jax.evaluation.evaluate import EvaluationError, evaluate_scripted, evaluate_workdir, sweep

    try:
        if FLAGS.policy == "scripted":
            if not FLAGS.task:
                raise EvaluationError("--policy scripted needs --task")
            h, w = parse_hw(FLAGS.image, "--image")
            cams = ("top",) if FLAGS.cameras is None else tuple(c for c in FLAGS.cameras if c != "none")
            r = evaluate_scripted(FLAGS.task, episodes=FLAGS.episodes, image_size=(h, w), cameras=cams,
                                  video=FLAGS.video, out=FLAGS.out, table_color=FLAGS.table_color,
                                  batch_size=FLAGS.batch_size or 50, episode_length=FLAGS.episode_length,
                                  recorder_seed=FLAGS.recorder_seed, physics_impl=FLAGS.physics_impl,
                                  eval_seed=10_000 if FLAGS.eval_seed is None else FLAGS.eval_seed)
        elif FLAGS.sweep:
            r = sweep(FLAGS.sweep, out=FLAGS.out or "runs/sweep", episodes=FLAGS.episodes, seeds=FLAGS.seeds,
                      checkpoint=FLAGS.checkpoint, table_color=FLAGS.table_color, wpm_occlusion=FLAGS.wpm_occlusion,
                      batch_size=FLAGS.batch_size, eval_seed=FLAGS.eval_seed, execution=FLAGS.execution)
            print(open(f"{r['out']}/sweep.md").read())
            return 0
        elif FLAGS.workdir:
            r = evaluate_workdir(FLAGS.workdir, episodes=FLAGS.episodes, seeds=FLAGS.seeds, checkpoint=FLAGS.checkpoint,
                                 table_color=FLAGS.table_color, wpm_occlusion=FLAGS.wpm_occlusion, video=FLAGS.video,
                                 out=FLAGS.out, batch_size=FLAGS.batch_size, task=FLAGS.task, eval_seed=FLAGS.eval_seed,
                                 cameras=FLAGS.cameras, episode_length=FLAGS.episode_length,
                                 execution=FLAGS.execution, physics_impl=FLAGS.physics_impl)
        else:
            raise EvaluationError("give --workdir, --sweep or --policy scripted --task T")
    except UserError as e:
        if FLAGS.debug:
            raise
        return report(e)
    from wavelet_jax.evaluation.report import table_markdown

    print(table_markdown(r["title"], r["table"]))
    return 0


if __name__ == "__main__":
    from wavelet_jax.cli import absl_flags_parser

    app.run(main, flags_parser=absl_flags_parser)
