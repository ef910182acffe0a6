//! The `rag` policy: the command the retrieved experiences agree on, without a language model (the
//! embedded default when no LLM is configured, and the LLM policy's fallback).
//!
//! Each retrieved experience votes its mode and its speed command with its similarity as the weight
//! (experiences less similar than zero do not vote). A tie goes to the conservative side: SA over FD,
//! `dec` over `keep` over `acc`.

use lap_proto::{Mode, SpeedCommand};

use crate::experience::Store;

/// A voted command and how strongly the retrieved experiences back it.
#[derive(Debug, Clone, PartialEq)]
pub struct Vote {
    pub mode: Mode,
    pub speed: SpeedCommand,
    /// The share of the voting weight behind the mode and behind the speed command, in (0, 1].
    pub mode_support: f32,
    pub speed_support: f32,
    /// The experiences that voted, with their similarity.
    pub voters: Vec<(u64, f32)>,
}

/// The vote of the experiences `hits` (ids and similarities, from an index over `store`); `None` when none
/// of them votes (no hit, none positive, or ids no longer in the store).
pub fn rag(store: &Store, hits: &[(u64, f32)]) -> Option<Vote> {
    let mut mode_weight = [0.0f32; 2];
    let mut speed_weight = [0.0f32; 3];
    let mut voters = Vec::with_capacity(hits.len());
    for &(id, similarity) in hits {
        let Some(experience) = store.get(id).filter(|_| similarity > 0.0) else { continue };
        mode_weight[mode_rank(experience.mode)] += similarity;
        speed_weight[speed_rank(experience.speed)] += similarity;
        voters.push((id, similarity));
    }
    let total: f32 = mode_weight.iter().sum();
    if voters.is_empty() || total <= 0.0 {
        return None;
    }
    // The first of the heaviest in conservative-first order.
    let heaviest =
        |weights: &[f32]| weights.iter().enumerate().fold(0, |best, (k, w)| if *w > weights[best] { k } else { best });
    let (m, s) = (heaviest(&mode_weight), heaviest(&speed_weight));
    Some(Vote {
        mode: [Mode::Sa, Mode::Fd][m],
        speed: [SpeedCommand::Dec, SpeedCommand::Keep, SpeedCommand::Acc][s],
        mode_support: mode_weight[m] / total,
        speed_support: speed_weight[s] / total,
        voters,
    })
}

/// Conservative first.
fn mode_rank(mode: Mode) -> usize {
    match mode {
        Mode::Sa => 0,
        Mode::Fd => 1,
    }
}

fn speed_rank(speed: SpeedCommand) -> usize {
    match speed {
        SpeedCommand::Dec => 0,
        SpeedCommand::Keep => 1,
        SpeedCommand::Acc => 2,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experience::Experience;
    use crate::index::{Flat, Index};
    use crate::scene::FEATURES;

    fn store_with(commands: &[(Mode, SpeedCommand, f32)]) -> (Store, Flat) {
        let dir = std::env::temp_dir().join(format!("lap-policy-{}-{}", std::process::id(), commands.len()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        let (mut store, _) = Store::open(&dir.join("u.jsonl")).expect("opens");
        let mut index = Flat::new(FEATURES);
        for (id, &(mode, speed, lead_gap)) in commands.iter().enumerate() {
            let mut features = vec![0.5; FEATURES];
            features[6] = lead_gap;
            let experience = Experience {
                id: id as u64,
                situation: format!("lead gap {lead_gap}"),
                features,
                mode,
                speed,
                rationale: String::new(),
                outcome: String::new(),
                provenance: "test".into(),
            };
            index.upsert(experience.id, &experience.features).expect("valid");
            store.put(experience).expect("put");
        }
        (store, index)
    }

    #[test]
    fn the_nearest_experiences_decide() {
        let (store, index) = store_with(&[
            (Mode::Sa, SpeedCommand::Dec, 0.05),
            (Mode::Sa, SpeedCommand::Keep, 0.1),
            (Mode::Fd, SpeedCommand::Acc, 1.0),
            (Mode::Fd, SpeedCommand::Acc, 0.95),
            (Mode::Fd, SpeedCommand::Keep, 0.9),
        ]);
        let mut query = vec![0.5; FEATURES];
        query[6] = 1.0;
        let vote = rag(&store, &index.search(&query, 3).expect("valid")).expect("votes");
        assert_eq!((vote.mode, vote.speed, vote.voters.len()), (Mode::Fd, SpeedCommand::Acc, 3), "{vote:?}");
        assert!(vote.mode_support == 1.0 && (0.6..0.7).contains(&vote.speed_support), "{vote:?}");
        query[6] = 0.0;
        let vote = rag(&store, &index.search(&query, 2).expect("valid")).expect("votes");
        assert_eq!((vote.mode, vote.speed), (Mode::Sa, SpeedCommand::Dec), "{vote:?}");
    }

    #[test]
    fn a_tie_goes_to_the_conservative_side_and_nothing_votes_for_nothing() {
        let (store, _) = store_with(&[(Mode::Fd, SpeedCommand::Acc, 1.0), (Mode::Sa, SpeedCommand::Dec, 1.0)]);
        let vote = rag(&store, &[(0, 0.8), (1, 0.8)]).expect("votes");
        assert_eq!((vote.mode, vote.speed, vote.mode_support), (Mode::Sa, SpeedCommand::Dec, 0.5));
        assert_eq!(rag(&store, &[]), None);
        assert_eq!(rag(&store, &[(0, -0.2), (7, 0.9)]), None, "a negative similarity and an unknown id do not vote");
    }
}
