//! Why the simulator rejects a control message.

/// Why a control message was rejected. Bad input never changes the physics: it is rejected
/// with one of these reasons, logged, counted in the Outcome and recorded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Rejection {
    /// The payload is not a `qloop.v1.Control`.
    Malformed,
    /// It names another episode.
    WrongEpisode,
    /// Its step was already answered (a repeat) or is in the past.
    RepeatedStep,
    /// Its step is in the future.
    FutureStep,
    /// It does not carry exactly one control value.
    Arity,
    /// NaN or infinite.
    NonFinite,
    /// Outside `[lambda_min, lambda_max]`.
    OutOfBounds,
    /// Sent by a controller that is not the active one for its step.
    InactiveController,
    /// A second control for a step already answered, from the same controller id, with another
    /// value: two senders use one id (a spoofed controller id, or two nodes started with the
    /// same `--id`). The first one was applied.
    Conflicting,
}

impl Rejection {
    /// Every reason, in the order of `Outcome.rejections` (the checks run in another order:
    /// see `SimSession::on_control`).
    pub const ALL: [Rejection; 9] = [
        Rejection::Malformed,
        Rejection::WrongEpisode,
        Rejection::RepeatedStep,
        Rejection::FutureStep,
        Rejection::Arity,
        Rejection::NonFinite,
        Rejection::OutOfBounds,
        Rejection::InactiveController,
        Rejection::Conflicting,
    ];

    /// Stable name used in logs and `Outcome.rejections`.
    pub fn name(self) -> &'static str {
        match self {
            Rejection::Malformed => "malformed",
            Rejection::WrongEpisode => "wrong-episode",
            Rejection::RepeatedStep => "repeated-step",
            Rejection::FutureStep => "future-step",
            Rejection::Arity => "arity",
            Rejection::NonFinite => "non-finite",
            Rejection::OutOfBounds => "out-of-bounds",
            Rejection::InactiveController => "inactive-controller",
            Rejection::Conflicting => "conflicting",
        }
    }
}
