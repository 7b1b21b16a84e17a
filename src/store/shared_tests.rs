//! The store's operations on both backends: each test body runs once on SQLite and once
//! on a throwaway PostgreSQL cluster (`on_both_backends!`), so the two give the same
//! answers. The writer's batch and lease tests are beside the writer.

use super::audit::Actor;
use super::tests::{new_run, node, on_both_backends};
use super::*;

fn actor() -> Actor {
    Actor::cli()
}

/// Create, conditional update and delete of a configuration: the precondition decides,
/// the revisions have no gaps, a deleted id stays reserved and its revisions readable.
async fn configs(store: Store, _url: DatabaseUrl) {
    let k = ConfigKind::Robot;
    let r1 = store
        .create_config(k, "arm", "{\"v\":1}", &actor())
        .await
        .unwrap();
    assert_eq!((r1.revision, r1.latest_revision), (1, 1));
    assert!(matches!(
        store.create_config(k, "arm", "{}", &actor()).await,
        Err(StoreError::Exists { .. })
    ));
    match store.update_config(k, "arm", 7, "{}", &actor()).await {
        Err(StoreError::RevisionMismatch {
            expected, current, ..
        }) => assert_eq!((expected, current), (7, 1)),
        other => panic!("{other:?}"),
    }
    let r2 = store
        .update_config(k, "arm", 1, "{\"v\":2}", &actor())
        .await
        .unwrap();
    assert_eq!(r2.revision, 2);
    assert!(matches!(
        store.update_config(k, "nobody", 1, "{}", &actor()).await,
        Err(StoreError::NotFound { .. })
    ));
    assert_eq!(
        store.get_config(k, "arm", None).await.unwrap().body,
        "{\"v\":2}"
    );
    assert_eq!(
        store.get_config(k, "arm", Some(1)).await.unwrap().body,
        "{\"v\":1}"
    );
    store
        .create_config(k, "base", "{}", &actor())
        .await
        .unwrap();
    let ids: Vec<String> = store
        .list_configs(k, None, 10)
        .await
        .unwrap()
        .into_iter()
        .map(|c| c.id)
        .collect();
    assert_eq!(ids, ["arm", "base"]);
    assert!(matches!(
        store.delete_config(k, "arm", 1, &actor()).await,
        Err(StoreError::RevisionMismatch { current: 2, .. })
    ));
    store.delete_config(k, "arm", 2, &actor()).await.unwrap();
    assert!(matches!(
        store.get_config(k, "arm", None).await,
        Err(StoreError::NotFound { .. })
    ));
    assert_eq!(
        store.get_config(k, "arm", Some(2)).await.unwrap().revision,
        2
    );
    assert!(matches!(
        store.create_config(k, "arm", "{}", &actor()).await,
        Err(StoreError::Exists { .. })
    ));
    let audit: Vec<(String, Option<u64>)> = store
        .audit(None, 10)
        .await
        .unwrap()
        .into_iter()
        .map(|a| (a.target, a.revision))
        .collect();
    assert_eq!(
        audit,
        [
            ("arm".to_owned(), Some(2)),
            ("base".to_owned(), Some(1)),
            ("arm".to_owned(), Some(2)),
            ("arm".to_owned(), Some(1)),
        ]
    );
}
on_both_backends!(configs_are_revised_under_their_precondition, configs);

/// Two stores (nodes) updating one configuration from the same revision at once: exactly
/// one wins each round, and the revisions are 1, 2, 3, … without a gap.
async fn racing_updates(a: Store, url: DatabaseUrl) {
    let b = node(&url, "node-b").await;
    let k = ConfigKind::Bank;
    a.create_config(k, "bank", "{}", &actor()).await.unwrap();
    let who = actor();
    for round in 1..=20u64 {
        let (ra, rb) = tokio::join!(
            a.update_config(k, "bank", round, "{\"by\":\"a\"}", &who),
            b.update_config(k, "bank", round, "{\"by\":\"b\"}", &who),
        );
        let wins = [&ra, &rb].iter().filter(|r| r.is_ok()).count();
        assert_eq!(wins, 1, "round {round}: {ra:?} {rb:?}");
        for r in [&ra, &rb] {
            match r {
                Ok(rev) => assert_eq!(rev.revision, round + 1),
                Err(StoreError::RevisionMismatch { current, .. }) => {
                    assert_eq!(*current, round + 1)
                }
                Err(e) => panic!("round {round}: {e}"),
            }
        }
    }
    for rev in 1..=21 {
        a.get_config(k, "bank", Some(rev)).await.unwrap();
    }
}
on_both_backends!(racing_conditional_updates_have_one_winner, racing_updates);

/// The run list's filters, and the counting and paging queries the two dialects spell
/// differently.
async fn runs_and_counts(store: Store, _url: DatabaseUrl) {
    for (id, label) in [("r1", "night shift"), ("r2", "day"), ("r3", "night test")] {
        let mut r = new_run(id);
        r.label = label.into();
        store.create_run(&r).await.unwrap();
    }
    let list = |f: RunFilter| {
        let store = store.clone();
        async move {
            let mut ids: Vec<String> = store
                .list_runs(&RunFilter { limit: 10, ..f })
                .await
                .unwrap()
                .into_iter()
                .map(|r| r.id)
                .collect();
            ids.sort();
            ids
        }
    };
    assert_eq!(
        list(RunFilter {
            label: Some("night".into()),
            ..RunFilter::default()
        })
        .await,
        ["r1", "r3"]
    );
    assert_eq!(
        list(RunFilter {
            status: Some(RunStatus::Open),
            robot_id: Some("robot".into()),
            ..RunFilter::default()
        })
        .await
        .len(),
        3
    );
    assert!(
        list(RunFilter {
            status: Some(RunStatus::Finished),
            ..RunFilter::default()
        })
        .await
        .is_empty()
    );
    let page = store
        .list_runs(&RunFilter {
            limit: 2,
            offset: 2,
            ..RunFilter::default()
        })
        .await
        .unwrap();
    assert_eq!(page.len(), 1);
    // Two chunks of r1 with a seq jump between: 0..10 and 100..105.
    for (first, count) in [(0u64, 10u32), (100, 5)] {
        let mut data = Vec::new();
        for seq in first..first + u64::from(count) {
            codec::put_sample(&mut data, seq, seq as i64, 0.0, None, &[0.0], &[]);
        }
        sqlx::query(
            "INSERT INTO sample_chunks (run_id, first_seq, count, data, t_min_ns, t_max_ns) VALUES ('r1', $1, $2, $3, $4, $5)",
        )
        .bind(first as i64)
        .bind(i64::from(count))
        .bind(data)
        .bind(first as i64)
        .bind((first + u64::from(count) - 1) as i64)
        .execute(store.pool())
        .await
        .unwrap();
    }
    assert_eq!(store.count_samples("r1", 0, u64::MAX).await.unwrap(), 15);
    assert_eq!(store.count_samples("r1", 5, 101).await.unwrap(), 7);
    assert_eq!(store.count_samples("r2", 0, u64::MAX).await.unwrap(), 0);
    assert_eq!(store.first_stored_seq_from("r1", 4).await.unwrap(), Some(4));
    assert_eq!(
        store.first_stored_seq_from("r1", 10).await.unwrap(),
        Some(100)
    );
    assert_eq!(store.first_stored_seq_from("r1", 105).await.unwrap(), None);
    let r1 = store.get_run("r1").await.unwrap();
    assert_eq!(
        store.seq_bounds_at(&r1, Some(7), Some(102)).await.unwrap(),
        Some((7, 102))
    );
    assert_eq!(
        (r1.lease_node.as_deref(), r1.lease_epoch),
        (Some("node-a"), 1)
    );
}
on_both_backends!(runs_list_count_and_page_alike, runs_and_counts);

/// A chain robot's run keeps its joint count, and its samples their angles after the
/// readings, on both backends.
async fn joint_angles(store: Store, _url: DatabaseUrl) {
    let mut run = new_run("arm");
    run.joint_count = 1;
    store.create_run(&run).await.unwrap();
    let mut data = Vec::new();
    for seq in 0..4u64 {
        codec::put_sample(
            &mut data,
            seq,
            seq as i64,
            0.0,
            None,
            &[0.5],
            &[0.1 * seq as f64],
        );
    }
    sqlx::query(
        "INSERT INTO sample_chunks (run_id, first_seq, count, data, t_min_ns, t_max_ns) VALUES ('arm', 0, 4, $1, 0, 3)",
    )
    .bind(data)
    .execute(store.pool())
    .await
    .unwrap();
    let run = store.get_run("arm").await.unwrap();
    assert_eq!(run.joint_count, 1);
    let samples = store.samples(&run, 1, 2).await.unwrap();
    let angles: Vec<Vec<f64>> = samples.iter().map(|s| s.joint_angles_rad.clone()).collect();
    assert_eq!(angles, [vec![0.1], vec![0.2]]);
    assert_eq!(samples[0].accelerations_m_s2, [0.5]);
}
on_both_backends!(
    a_chain_runs_joint_angles_are_stored_with_its_samples,
    joint_angles
);

/// A run's lease: another node is refused while it runs (with the time left), takes the
/// run over once it expired at a new epoch, and then the first node can neither end nor
/// finish the run. A takeover keeps the run's owner.
async fn leases(a: Store, url: DatabaseUrl) {
    let b = node(&url, "node-b").await;
    a.create_run(&NewRun {
        owner: Some("cell-3".into()),
        ..new_run("r1")
    })
    .await
    .unwrap();
    match b.acquire_run("r1").await {
        Err(StoreError::Lease(LeaseError::Held {
            node,
            epoch,
            retry_after,
            ..
        })) => {
            assert_eq!((node.as_str(), epoch), ("node-a", 1));
            assert!(
                retry_after <= std::time::Duration::from_millis(300),
                "{retry_after:?}"
            );
        }
        other => panic!("{other:?}"),
    }
    // A heartbeat keeps it.
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    assert_eq!(a.renew_leases().await.unwrap(), 1);
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    assert!(b.acquire_run("r1").await.is_err(), "renewed 200 ms ago");
    tokio::time::sleep(std::time::Duration::from_millis(250)).await;
    let taken = b.acquire_run("r1").await.unwrap();
    assert_eq!(taken.lease_epoch, 2);
    assert_eq!(taken.owner.as_deref(), Some("cell-3"), "the owner stays");
    // An expired lease is not revived by the old holder's heartbeat.
    assert_eq!(a.renew_leases().await.unwrap(), 0);
    assert!(!a.interrupt_run("r1", 1).await.unwrap());
    assert!(matches!(
        a.finalize_run("r1", 1, &serde_json::json!({}), &[]).await,
        Err(StoreError::Lease(LeaseError::Lost { epoch: 1, .. }))
    ));
    let r = b.get_run("r1").await.unwrap();
    assert_eq!(
        (r.status, r.lease_node.as_deref(), r.lease_epoch),
        (RunStatus::Open, Some("node-b"), 2)
    );
    // Its holder ends it; then anyone may take it at once.
    assert!(b.interrupt_run("r1", 2).await.unwrap());
    assert_eq!(a.acquire_run("r1").await.unwrap().lease_epoch, 3);
    a.finalize_run("r1", 3, &serde_json::json!({}), &[])
        .await
        .unwrap();
    assert!(
        b.acquire_run("r1").await.is_err(),
        "a finished run is nobody's"
    );
    // A serving node that restarts takes back only its own open runs.
    a.create_run(&new_run("r2")).await.unwrap();
    b.create_run(&new_run("r3")).await.unwrap();
    let (_, marked) = Store::open(&url, Durability::Normal, b.node().clone())
        .await
        .unwrap();
    assert_eq!(marked, 1);
    assert_eq!(a.get_run("r2").await.unwrap().status, RunStatus::Open);
    let r3 = a.get_run("r3").await.unwrap();
    assert_eq!((r3.status, r3.lease_epoch), (RunStatus::Interrupted, 2));
    // A run whose node stopped renewing is ended once its lease is a period past expiry.
    assert_eq!(b.reap_expired().await.unwrap(), 0);
    tokio::time::sleep(std::time::Duration::from_millis(650)).await;
    assert_eq!(b.reap_expired().await.unwrap(), 1);
    let r2 = b.get_run("r2").await.unwrap();
    assert_eq!((r2.status, r2.lease_epoch), (RunStatus::Interrupted, 1));
    // Not a takeover: its holder still ends it under its lease; then anyone takes it.
    assert!(!a.interrupt_run("r2", 1).await.unwrap(), "no longer open");
    assert_eq!(b.acquire_run("r2").await.unwrap().lease_epoch, 2);
}
on_both_backends!(a_run_lease_fences_the_node_that_lost_it, leases);

/// Schema versions: current after open; a database a newer flexstate migrated is refused.
async fn schema(store: Store, url: DatabaseUrl) {
    let (applied, known) = store.schema_versions().await.unwrap();
    assert_eq!(applied, known);
    assert_eq!(known, 15);
    sqlx::query(
        "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time) \
         VALUES (99, 'from the future', TRUE, $1, 0)",
    )
    .bind(vec![0u8; 48])
    .execute(store.pool())
    .await
    .unwrap();
    match Store::connect(&url, Durability::Normal).await {
        Err(
            e @ StoreError::SchemaTooNew {
                applied: 99,
                known: k,
            },
        ) if k == known => {
            assert!(e.to_string().contains("schema 99"), "{e}")
        }
        other => panic!("{other:?}"),
    }
}
on_both_backends!(a_newer_schema_is_refused, schema);

/// On PostgreSQL every pooled connection ends a transaction left idle (a paused node's), so
/// its row locks cannot stall the other nodes (`backend::IDLE_IN_TRANSACTION_S`).
async fn idle_transactions(store: Store, _url: DatabaseUrl) {
    if store.backend() != super::backend::Backend::Postgres {
        return;
    }
    let (timeout,): (String,) = sqlx::query_as("SHOW idle_in_transaction_session_timeout")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(timeout, "10s");
}
on_both_backends!(an_idle_transaction_is_ended_on_postgres, idle_transactions);

/// Tokens: made, found by their secret, revoked.
async fn tokens(store: Store, _url: DatabaseUrl) {
    let secret = store
        .create_token("ops", super::tokens::Role::Operator, &actor())
        .await
        .unwrap();
    assert_eq!(
        store.authenticate(&secret).await.unwrap().map(|(n, _)| n),
        Some("ops".to_owned())
    );
    assert!(
        store
            .create_token("ops", super::tokens::Role::Admin, &actor())
            .await
            .is_err()
    );
    store.revoke_token("ops", &actor()).await.unwrap();
    assert_eq!(store.authenticate(&secret).await.unwrap(), None);
}
on_both_backends!(tokens_alike, tokens);
