//! What the skill tests share: the skill worlds (test data, not part of `hmf`'s API).

pub mod skill_worlds;
