//! The two joint orders as distinct types, so that an array in one order cannot be used where
//! the other is meant.
//!
//! SDK order (the wire): FR, FL, RR, RL, each (hip, thigh, calf).
//! Policy order (Isaac Gym training): FL, FR, RL, RR, each (hip, thigh, calf).

use crate::robot::wire::NUM_JOINTS;

/// Joint names in SDK (wire) order.
pub const SDK_JOINT_NAMES: [&str; NUM_JOINTS] = [
    "FR_hip", "FR_thigh", "FR_calf", "FL_hip", "FL_thigh", "FL_calf", "RR_hip", "RR_thigh",
    "RR_calf", "RL_hip", "RL_thigh", "RL_calf",
];

/// The map HIMLoco's Aliengo deployers use: policy index i takes SDK index `MAP[i]`.
pub const DEFAULT_SDK_INDEX_OF_POLICY: [usize; NUM_JOINTS] = [3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8];

/// Which joint of a leg (SDK index modulo 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    Hip,
    Thigh,
    Calf,
}

impl JointKind {
    pub fn of_sdk_index(i: usize) -> JointKind {
        match i % 3 {
            0 => JointKind::Hip,
            1 => JointKind::Thigh,
            _ => JointKind::Calf,
        }
    }
}

/// True for the right legs (FR, RR) in SDK order, whose hip limits are mirrored.
pub fn is_right_leg_sdk(i: usize) -> bool {
    matches!(i / 3, 0 | 2)
}

/// Twelve values in SDK order.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Sdk<T>(pub [T; NUM_JOINTS]);

/// Twelve values in policy order.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Policy<T>(pub [T; NUM_JOINTS]);

/// A permutation between the two orders: `policy[i] = sdk[sdk_index_of_policy[i]]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JointMap {
    sdk_index_of_policy: [usize; NUM_JOINTS],
    policy_index_of_sdk: [usize; NUM_JOINTS],
}

/// The map given is not a permutation of 0..12.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("joint map {0:?} is not a permutation of 0..11")]
pub struct NotAPermutation(pub Vec<usize>);

impl JointMap {
    pub fn new(sdk_index_of_policy: [usize; NUM_JOINTS]) -> Result<JointMap, NotAPermutation> {
        let mut policy_index_of_sdk = [usize::MAX; NUM_JOINTS];
        for (p, &s) in sdk_index_of_policy.iter().enumerate() {
            if s >= NUM_JOINTS || policy_index_of_sdk[s] != usize::MAX {
                return Err(NotAPermutation(sdk_index_of_policy.to_vec()));
            }
            policy_index_of_sdk[s] = p;
        }
        Ok(JointMap {
            sdk_index_of_policy,
            policy_index_of_sdk,
        })
    }

    pub fn sdk_index_of_policy(&self) -> &[usize; NUM_JOINTS] {
        &self.sdk_index_of_policy
    }

    pub fn to_policy<T: Copy>(&self, sdk: &Sdk<T>) -> Policy<T> {
        Policy(std::array::from_fn(|p| sdk.0[self.sdk_index_of_policy[p]]))
    }

    pub fn to_sdk<T: Copy>(&self, policy: &Policy<T>) -> Sdk<T> {
        Sdk(std::array::from_fn(|s| {
            policy.0[self.policy_index_of_sdk[s]]
        }))
    }

    /// The joint names in policy order that this map implies.
    pub fn policy_joint_names(&self) -> [&'static str; NUM_JOINTS] {
        std::array::from_fn(|p| SDK_JOINT_NAMES[self.sdk_index_of_policy[p]])
    }
}

impl Default for JointMap {
    fn default() -> Self {
        JointMap::new(DEFAULT_SDK_INDEX_OF_POLICY).expect("the default map is a permutation")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_map_puts_front_left_first_and_is_its_own_inverse() {
        let map = JointMap::default();
        assert_eq!(
            map.policy_joint_names(),
            [
                "FL_hip", "FL_thigh", "FL_calf", "FR_hip", "FR_thigh", "FR_calf", "RL_hip",
                "RL_thigh", "RL_calf", "RR_hip", "RR_thigh", "RR_calf"
            ]
        );
        let sdk = Sdk(std::array::from_fn(|i| i as f32));
        let policy = map.to_policy(&sdk);
        assert_eq!(policy.0[0], 3.0);
        assert_eq!(map.to_sdk(&policy), sdk);
        // Applying the policy->sdk permutation to SDK data is the same as sdk->policy.
        assert_eq!(map.to_sdk(&Policy(sdk.0)).0, policy.0);
    }

    #[test]
    fn rejects_non_permutations() {
        assert!(JointMap::new([0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]).is_err());
        assert!(JointMap::new([12, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]).is_err());
    }
}
