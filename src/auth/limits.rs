//! Request-rate limits on REST (issue 17): GCRA buckets (`governor`) per token, for
//! authenticated requests, and per client address, for the others (authentication off, or
//! a request whose token is refused: guessing costs the address's bucket). A client looping
//! on the API slows down itself and not the other cells, even those behind the same NAT
//! address with tokens of their own. Over a limit: 429 with `Retry-After`
//! (`ServiceError::RateLimited`).
//!
//! What it does not do: limit the health checks and `/openapi.json` (they bypass the token
//! check), or gRPC (a run stream is bounded by the per-token run limit and HTTP/2's
//! concurrent streams instead).

use std::net::IpAddr;
use std::num::NonZeroU32;
use std::time::Duration;

use governor::clock::{Clock, DefaultClock};
use governor::state::keyed::DefaultKeyedStateStore;
use governor::{Quota, RateLimiter};

use super::Caller;
use crate::error::ServiceError;

type Keyed<K> = RateLimiter<K, DefaultKeyedStateStore<K>, DefaultClock>;

/// The two sets of buckets.
#[derive(Debug)]
pub struct RateLimits {
    per_token: Keyed<String>,
    per_address: Keyed<IpAddr>,
    clock: DefaultClock,
}

impl RateLimits {
    /// Buckets of `per_s` requests per second on average and `burst` at once (the
    /// settings' `rate_limit_per_s` and `rate_limit_burst`, checked).
    pub fn new(per_s: f64, burst: usize) -> Self {
        let period = Duration::from_secs_f64(1.0 / per_s);
        let burst =
            NonZeroU32::new(u32::try_from(burst).unwrap_or(u32::MAX)).unwrap_or(NonZeroU32::MIN);
        let quota = Quota::with_period(period)
            .unwrap_or_else(|| Quota::per_second(NonZeroU32::MAX))
            .allow_burst(burst);
        Self {
            per_token: RateLimiter::keyed(quota),
            per_address: RateLimiter::keyed(quota),
            clock: DefaultClock::default(),
        }
    }

    /// Lets `caller`'s request through, or says when to retry: an authenticated request
    /// takes from its token's bucket, any other from its address's.
    pub fn check(&self, caller: &Caller) -> Result<(), ServiceError> {
        match (&caller.identity, caller.peer.addr) {
            (Some(id), _) => self
                .per_token
                .check_key(&id.name)
                .map_err(|n| self.limited(format!("token '{}'", id.name), n)),
            (None, Some(addr)) => self
                .per_address
                .check_key(&addr.ip())
                .map_err(|n| self.limited(format!("client address {}", addr.ip()), n)),
            (None, None) => Ok(()),
        }
    }

    fn limited(
        &self,
        subject: String,
        not_until: governor::NotUntil<<DefaultClock as Clock>::Instant>,
    ) -> ServiceError {
        let wait = not_until.wait_time_from(self.clock.now());
        ServiceError::RateLimited {
            subject,
            retry_after_s: wait.as_secs_f64().ceil().max(1.0) as u64,
        }
    }

    /// Forgets buckets that are full again (called every second, so a scan of addresses
    /// cannot grow them without bound).
    pub fn forget_idle(&self) {
        self.per_token.retain_recent();
        self.per_address.retain_recent();
    }
}
