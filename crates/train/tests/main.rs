//! The integration tests of `train`, one binary so that libtorch and the
//! crate graph are linked once (each module was a binary of its own).

mod chunked_backward;
mod feature_cache_key;
mod optim_groups;
mod policy_flare;
#[path = "../../models/tests/support/torch_rng.rs"]
mod torch_rng;
mod trainer_strategies;

use torch_rng::torch_rng;
