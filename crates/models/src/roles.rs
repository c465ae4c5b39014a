//! What each encoder parameter is to the optimiser and the loaders, recorded when the
//! module that owns it is built, as the variable's var-store group (tch's
//! `nn::Path::set_group`), instead of being read back from its name afterwards.
//!
//! * The stage sets the layer-wise learning-rate decay: the embeddings (patch
//!   embedding, [CLS], positional embedding, CLIP's `ln_pre`), block `i`, or the top
//!   (final norm, CLIP's `proj`, the added modules, a ResNet: everything else).
//! * The kind sets weight decay and loading: a weight decays unless its rank is ≤ 1
//!   (norms, biases); a table (a token, CoIn's γ, a level embedding) never does; a
//!   positional table neither, and a checkpoint's one for another image size is resampled.

use std::collections::HashMap;

use tch::nn;

/// Where a parameter sits for layer-wise decay.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    Embeddings,
    Block(usize),
    /// The default of every variable built without a recorded role.
    Top,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamKind {
    Weight,
    /// A token or a learned scale/embedding table: no weight decay whatever its rank.
    Table,
    /// A positional embedding: a table that loaders resample to the model's grid.
    Positional,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParamRole {
    pub stage: Stage,
    pub kind: ParamKind,
}

const KINDS: usize = 3;

impl ParamRole {
    pub const TOP: ParamRole = ParamRole { stage: Stage::Top, kind: ParamKind::Weight };

    pub fn embeddings(kind: ParamKind) -> ParamRole {
        ParamRole { stage: Stage::Embeddings, kind }
    }

    pub fn block(i: usize) -> ParamRole {
        ParamRole { stage: Stage::Block(i), kind: ParamKind::Weight }
    }

    pub fn top(kind: ParamKind) -> ParamRole {
        ParamRole { stage: Stage::Top, kind }
    }

    /// `p` with this role for every variable built under it (sub-paths keep it).
    pub fn on<'a>(self, p: &nn::Path<'a>) -> nn::Path<'a> {
        p.set_group(self.group())
    }

    /// The var-store group: 0, tch's default, is a top weight.
    fn group(self) -> usize {
        let stage = match self.stage {
            Stage::Top => 0,
            Stage::Embeddings => 1,
            Stage::Block(i) => 2 + i,
        };
        let kind = match self.kind {
            ParamKind::Weight => 0,
            ParamKind::Table => 1,
            ParamKind::Positional => 2,
        };
        stage * KINDS + kind
    }

    fn of_group(group: usize) -> ParamRole {
        let stage = match group / KINDS {
            0 => Stage::Top,
            1 => Stage::Embeddings,
            s => Stage::Block(s - 2),
        };
        let kind = match group % KINDS {
            0 => ParamKind::Weight,
            1 => ParamKind::Table,
            _ => ParamKind::Positional,
        };
        ParamRole { stage, kind }
    }

    /// The layer-decay id: 0 the embeddings, `i + 1` block `i`, `depth + 1` the top.
    pub fn layer_id(self, depth: usize) -> usize {
        match self.stage {
            Stage::Embeddings => 0,
            Stage::Block(i) => (i + 1).min(depth + 1),
            Stage::Top => depth + 1,
        }
    }

    /// Whether weight decay applies to a parameter of this role and `rank`.
    pub fn decays(self, rank: usize) -> bool {
        self.kind == ParamKind::Weight && rank > 1
    }
}

/// The role of every trainable variable of `vs`, by name (frozen ones keep theirs).
pub fn roles_of(vs: &nn::VarStore) -> HashMap<String, ParamRole> {
    let variables = vs.variables_.lock().expect("the var store's lock is not poisoned");
    let group_of: HashMap<usize, usize> =
        variables.trainable_variables.iter().map(|v| (v.tensor.data_ptr() as usize, v.group)).collect();
    variables
        .named_variables
        .iter()
        .filter_map(|(name, t)| Some((name.clone(), ParamRole::of_group(*group_of.get(&(t.data_ptr() as usize))?))))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_role_survives_its_group() {
        let mut roles = vec![ParamRole::TOP];
        for kind in [ParamKind::Weight, ParamKind::Table, ParamKind::Positional] {
            roles.extend([
                ParamRole::embeddings(kind),
                ParamRole::top(kind),
                ParamRole { stage: Stage::Block(11), kind },
            ]);
        }
        for role in roles {
            assert_eq!(ParamRole::of_group(role.group()), role);
        }
        assert_eq!(ParamRole::of_group(0), ParamRole::TOP, "tch's default group is a top weight");
    }
}
