//! `autointervene sim demo`: the whole method on the simulated rig, one command
//! ([`evaluation::demo`] runs it; the folder's layout is described there).

use anyhow::Result;
use clap::Args;
use sim::TaskKind;
use std::path::PathBuf;

/// `sim demo`
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Task (default potato_transfer); see --all-tasks.
    #[arg(long, default_value = "potato_transfer")]
    pub task: TaskKind,
    /// Every task, one after the other (overrides --task).
    #[arg(long)]
    pub all_tasks: bool,
    /// The policy head: act, diffusion or flow_matching.
    #[arg(long, default_value = "act")]
    pub head: String,
    /// Adaptation rounds after the initial policy (2: R0..R2; 3 adds R3).
    #[arg(long, default_value_t = 2)]
    pub rounds: u32,
    /// Unassisted evaluation rollouts per policy.
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Successful rollouts with an intervention retained per round.
    #[arg(long)]
    pub collect: Option<u64>,
    /// The most collection rollouts per round.
    #[arg(long)]
    pub max_collect: Option<u64>,
    /// Training demonstrations (D(0)).
    #[arg(long)]
    pub demos: Option<u64>,
    /// Calibration demonstrations (D_cal).
    #[arg(long)]
    pub calibration: Option<u64>,
    /// Additional full demonstrations for the "Additional Full Data" baseline.
    #[arg(long)]
    pub extra: Option<u64>,
    /// Optimiser steps of a policy trained from scratch (default 8000; 4000 with the small
    /// CNN).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Optimiser steps of a round's fine-tuning.
    #[arg(long)]
    pub finetune_steps: Option<u64>,
    /// The policies' observation backbone (`train --backbone`): efficientnet-lite0
    /// (ImageNet-pretrained, frozen, the default) or small-cnn (trained from scratch).
    #[arg(long)]
    pub backbone: Option<String>,
    /// With the pretrained backbone: the stride of the map the policies' tokens come from
    /// (`train --token-stride`, 16 or 32).
    #[arg(long)]
    pub token_stride: Option<u64>,
    /// Network input size HxW (default 96x128, the cameras' own size; 48x64 with the small
    /// CNN).
    #[arg(long)]
    pub image: Option<String>,
    /// Transformer width of the networks trained from scratch (`train --d-model`; default 128,
    /// 64 with the small CNN).
    #[arg(long)]
    pub d_model: Option<u64>,
    /// Their transformer feed-forward width (`train --ff`; default 512, 256 with the small CNN).
    #[arg(long)]
    pub ff: Option<u64>,
    /// Their transformer blocks per stack (`train --layers`; default 1).
    #[arg(long)]
    pub layers: Option<u64>,
    /// Random image shift of the training augmentation, pixels (default 2; the small CNN only:
    /// the pretrained backbone's maps are cached, so its runs have none).
    #[arg(long)]
    pub augment_shift: Option<u64>,
    /// Peak learning rate of every training, from scratch and fine-tuning (`train --lr`;
    /// default 1e-3: the 160 k-parameter ACT at 3e-4, ACT's own default, ended 4000 steps at
    /// a training loss of 0.111 and succeeded in 4 of 80 nominal episodes; at 1e-3, 0.075 and
    /// 11 of 80).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Camera size WxH of the simulated cameras (default 128x96).
    #[arg(long)]
    pub cameras: Option<String>,
    /// Leave out the "Human" baseline.
    #[arg(long)]
    pub no_human: bool,
    /// Leave out "Additional Full Data".
    #[arg(long)]
    pub no_additional: bool,
    /// Train "Additional Full Data" from scratch for --steps (as Initial) instead of
    /// fine-tuning the initial policy on the 40 demonstrations for as many steps as the
    /// intervention rounds together.
    #[arg(long)]
    pub additional_from_scratch: bool,
    /// Episode time limit, seconds (default: the task's, 60 s Transfer, 90 s the others).
    #[arg(long)]
    pub time_limit_s: Option<f64>,
    /// Time limit of the unassisted evaluations, seconds (default: the task's, 30 s for
    /// Transfer, whose unassisted successes took 11-17 s, 22 of 23 in four earlier evaluation
    /// sets, one 36 s, while a failure runs to the limit; 90 s, the episode's, for Plant
    /// Sorting and Lidded Box Packing, whose expert runs take 40 s and more; never more than
    /// the episode's limit. The collections, where the operator's recoveries take longer,
    /// keep the episode time limit).
    #[arg(long)]
    pub eval_time_limit_s: Option<f64>,
    /// A few-minute run of every stage at toy sizes (CI): 3+2 demonstrations, 1 extra, 48x64
    /// cameras, 24x32 network input, 40 training steps, 2 evaluation rollouts, 30 s episodes,
    /// one round.
    #[arg(long)]
    pub quick: bool,
    /// Evaluation episodes run at once (`sim eval --jobs`; default: one per core). Results do
    /// not depend on it (each episode gets a fresh rig and its own noise seed), so it is not
    /// part of the plan and may change when resuming.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Base seed of layouts, perturbations and training.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Deployment config (the engine's tables and [runtime]); default: the paper's values
    /// (`examples/sim.toml`, embedded) with the task's time limit.
    #[arg(long, value_name = "CFG")]
    pub config: Option<PathBuf>,
    /// The output folder (resumed when it holds an earlier run's stages).
    #[arg(long, value_name = "DIR", default_value = "out/sim-demo")]
    pub out: PathBuf,
}

/// Runs `sim demo`.
pub fn run(a: DemoArgs) -> Result<()> {
    let tasks = if a.all_tasks {
        TaskKind::ALL.to_vec()
    } else {
        vec![a.task]
    };
    let rows = evaluation::demo::run(&evaluation::demo::DemoOptions {
        tasks,
        head: a.head,
        rounds: a.rounds,
        episodes: a.episodes,
        collect: a.collect,
        max_collect: a.max_collect,
        demos: a.demos,
        calibration: a.calibration,
        extra: a.extra,
        steps: a.steps,
        finetune_steps: a.finetune_steps,
        backbone: a.backbone,
        token_stride: a.token_stride,
        image: a.image,
        d_model: a.d_model,
        ff: a.ff,
        layers: a.layers,
        augment_shift: a.augment_shift,
        lr: a.lr,
        cameras: a.cameras,
        no_human: a.no_human,
        no_additional: a.no_additional,
        additional_from_scratch: a.additional_from_scratch,
        time_limit_s: a.time_limit_s,
        eval_time_limit_s: a.eval_time_limit_s,
        quick: a.quick,
        jobs: a.jobs,
        seed: a.seed,
        config: a.config,
        out: a.out,
        command: evaluation::progress::command_line(),
    })?;
    println!("{}", evaluation::demo::markdown(&rows));
    Ok(())
}
