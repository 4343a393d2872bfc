//! The queue's schema, versioned: plain SQL files compiled in and a version table, applied at start
//! in one transaction under an advisory lock, so hosts starting together apply each step once.

use super::QueueError;

/// Every migration, in order; a migration is never edited once released, only followed.
const MIGRATIONS: &[(i32, &str, &str)] = &[(1, "jobs", include_str!("migrations/0001_jobs.sql"))];

/// Bring `schema` to the newest version this binary knows; refuse a newer one.
pub(super) async fn apply(c: &mut deadpool_postgres::Client, schema: &str) -> Result<(), QueueError> {
    let tx = c.transaction().await?;
    tx.execute("SELECT pg_advisory_xact_lock(hashtext('lampshade:' || $1))", &[&schema]).await?;
    // The schema name was checked by the config (lower-case letters, digits, '_').
    tx.batch_execute(&format!(
        "CREATE SCHEMA IF NOT EXISTS {schema};
         CREATE TABLE IF NOT EXISTS {schema}.schema_version (
             version integer PRIMARY KEY, name text NOT NULL, applied_at timestamptz NOT NULL DEFAULT now());
         SET LOCAL search_path TO {schema}"
    ))
    .await?;
    let found: i32 = tx.query_one("SELECT COALESCE(max(version), 0) FROM schema_version", &[]).await?.get(0);
    let known = MIGRATIONS.last().map_or(0, |m| m.0);
    if found > known {
        tx.rollback().await?;
        return Err(QueueError::Newer { schema: schema.to_string(), found, known });
    }
    for (version, name, sql) in MIGRATIONS.iter().filter(|m| m.0 > found) {
        tx.batch_execute(sql).await?;
        tx.execute("INSERT INTO schema_version (version, name) VALUES ($1, $2)", &[version, name]).await?;
        tracing::info!(schema, version, name, "queue schema migrated");
    }
    tx.commit().await?;
    Ok(())
}
