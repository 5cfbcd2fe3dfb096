//! How a cached step's feature is pooled from Uni-Hand's outputs: over the latent tokens of a
//! window, over the two hands, and over samples. Stored in every cache's meta.

use serde::{Deserialize, Serialize};

/// Which tokens of a window's denoised HM latents (N_p past + N_f future) are averaged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TokenPooling {
    /// Mean of the N_f denoised future tokens (the default: the forecast itself).
    #[default]
    FutureMean,
    /// The last past token (the encoding of the observed frame f).
    LastPast,
    /// Mean of all N_p + N_f tokens.
    AllMean,
    /// Mean of the N_p past tokens: what the hand encoder knows of the observed track and
    /// frames, without forecasting (the past-tokens arm of `experiments run --arms`).
    PastMean,
}

/// Which hands a step's feature comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum HandPooling {
    /// Mean over the hands whose window is usable (the default).
    #[default]
    Mean,
    /// The right hand only (invalid where its window is unusable).
    Right,
    /// The left hand only.
    Left,
}

/// The full pooling rule of a cache.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Pooling {
    #[serde(default)]
    pub tokens: TokenPooling,
    #[serde(default)]
    pub hands: HandPooling,
    /// Samples per window (independent noise, seeds derived from the cache seed); the feature
    /// is their mean.
    #[serde(default = "one")]
    pub samples: usize,
    /// Also store every window's full latent sequence ([n, S, 2, L, d] per shard, left then right).
    #[serde(default)]
    pub sequences: bool,
}

fn one() -> usize {
    1
}

impl Default for Pooling {
    fn default() -> Self {
        Pooling {
            tokens: TokenPooling::default(),
            hands: HandPooling::default(),
            samples: 1,
            sequences: false,
        }
    }
}

impl Pooling {
    /// A one-line description, e.g. "tokens future-mean / hands mean / 1 sample".
    pub fn describe(&self) -> String {
        let name = |v: serde_json::Value| v.as_str().unwrap_or_default().to_string();
        format!(
            "tokens {} / hands {} / {} sample{}{}",
            name(serde_json::to_value(self.tokens).expect("enum serialises")),
            name(serde_json::to_value(self.hands).expect("enum serialises")),
            self.samples,
            if self.samples == 1 { "" } else { "s" },
            if self.sequences {
                " / full sequences stored"
            } else {
                ""
            }
        )
    }

    /// The token range [from, to) of a window with `n_past` + `n_future` tokens.
    pub fn token_range(&self, n_past: usize, n_future: usize) -> (usize, usize) {
        match self.tokens {
            TokenPooling::FutureMean => (n_past, n_past + n_future),
            TokenPooling::LastPast => (n_past - 1, n_past),
            TokenPooling::AllMean => (0, n_past + n_future),
            TokenPooling::PastMean => (0, n_past),
        }
    }

    /// Whether only past tokens are pooled (they need no sampling: the encoder gives them).
    pub fn past_only(&self) -> bool {
        matches!(self.tokens, TokenPooling::LastPast | TokenPooling::PastMean)
    }

    /// Whether a hand (0 = left, 1 = right) contributes.
    pub fn uses_hand(&self, hand: usize) -> bool {
        match self.hands {
            HandPooling::Mean => true,
            HandPooling::Left => hand == 0,
            HandPooling::Right => hand == 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_hands_and_serde_defaults() {
        let p = Pooling::default();
        assert_eq!(p.token_range(10, 4), (10, 14));
        assert_eq!(
            Pooling {
                tokens: TokenPooling::LastPast,
                ..p
            }
            .token_range(10, 4),
            (9, 10)
        );
        assert_eq!(
            Pooling {
                tokens: TokenPooling::AllMean,
                ..p
            }
            .token_range(10, 4),
            (0, 14)
        );
        let past = Pooling {
            tokens: TokenPooling::PastMean,
            ..p
        };
        assert_eq!(past.token_range(10, 4), (0, 10));
        assert!(past.past_only() && !p.past_only());
        assert!(
            Pooling {
                hands: HandPooling::Right,
                ..p
            }
            .uses_hand(1)
                && !Pooling {
                    hands: HandPooling::Right,
                    ..p
                }
                .uses_hand(0)
        );
        let back: Pooling = serde_json::from_str(r#"{"tokens":"last-past"}"#).unwrap();
        assert_eq!(
            back,
            Pooling {
                tokens: TokenPooling::LastPast,
                ..Pooling::default()
            }
        );
        assert_eq!(p.describe(), "tokens future-mean / hands mean / 1 sample");
    }
}
