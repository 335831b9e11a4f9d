/// What attention the model must capture during a step, for the router to route the next one.
///
/// Capture costs device-to-host copies, so the model captures exactly this and nothing more.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Needs {
    /// The per-head text→vision block `[N_H, L_t, L_v]` of this layer, for task relevance
    /// ([`PreviousStep::per_head`](crate::PreviousStep::per_head)).
    pub per_head_layer: Option<usize>,
    /// The head-mean text→vision block `[L_t, L_v]` of every layer, for TVCache's layer entropies
    /// ([`PreviousStep::head_mean`](crate::PreviousStep::head_mean)).
    pub head_mean_all_layers: bool,
    /// One entropy per layer of the head-mean full attention (all query rows, all keys), for
    /// VLA-Cache's schedule ([`PreviousStep::full_entropy`](crate::PreviousStep::full_entropy)).
    pub full_entropy_all_layers: bool,
}

impl Needs {
    /// Nothing at all (vanilla).
    pub const NOTHING: Needs = Needs {
        per_head_layer: None,
        head_mean_all_layers: false,
        full_entropy_all_layers: false,
    };

    /// Whether nothing needs to be captured.
    pub fn is_nothing(&self) -> bool {
        *self == Needs::NOTHING
    }
}
