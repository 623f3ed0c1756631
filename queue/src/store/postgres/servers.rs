//! The live servers on PostgreSQL: a row per server renewed by its
//! heartbeats, and a session lock on a connection of its own that dies
//! with the process, so a dead server is known at once.

use super::{DEAD_SERVERS, LOCK_NAMESPACE, PgStore, Q, Registration};
use crate::store::{ServerInfo, ServerRow, StoreError, WorkerRow, now_micros};
use sqlx::Connection;
use sqlx::postgres::PgConnection;
use std::sync::atomic::Ordering;

impl PgStore {
    pub async fn workers(&self, now: i64) -> Result<Vec<WorkerRow>, StoreError> {
        let servers: Vec<ServerRow> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT id, role, name, host, pid, threads, started_at, heartbeat_at, units_done \
             FROM servers WHERE threads > 0 AND id NOT IN ({DEAD_SERVERS}) ORDER BY name, id"
        )))
        .bind(now)
        .fetch_all(&self.pool)
        .await?;
        Q::fleet(&self.pool, servers).await
    }

    /// Enters this server in `servers` and takes its session lock on a
    /// connection of its own (kept outside the pool, so it lives exactly as
    /// long as this process or the connection does).
    pub async fn register_server(
        &self,
        info: &ServerInfo,
        now: i64,
        until: i64,
    ) -> Result<(), StoreError> {
        *self.info.lock().await = Some(info.clone());
        let lock_key = self.upsert_server(info, now, until, 0).await?;
        let mut registration = self.registration.lock().await;
        let connection = self.take_lock(lock_key).await?;
        *registration = Some(Registration {
            lock_key,
            connection: Some(connection),
        });
        self.registered.store(true, Ordering::SeqCst);
        Ok(())
    }

    pub(super) async fn take_lock(&self, lock_key: i32) -> Result<PgConnection, StoreError> {
        let mut connection = PgConnection::connect_with(&self.options).await?;
        sqlx::query("SELECT pg_advisory_lock($1, $2)")
            .bind(LOCK_NAMESPACE)
            .bind(lock_key)
            .execute(&mut connection)
            .await?;
        sqlx::query("UPDATE servers SET locked_at = now() WHERE id = $1")
            .bind(&*self.server_id)
            .execute(&mut connection)
            .await?;
        Ok(connection)
    }

    /// Renews this server's row, and takes its lock again if the lock's
    /// connection died (PostgreSQL restarted, say). A server some reaper
    /// found dead meanwhile comes back as a new entry: the jobs it had
    /// were requeued, and their attempts here are fenced out.
    /// Inserts or renews this server's row; its lock key.
    pub(super) async fn upsert_server(
        &self,
        info: &ServerInfo,
        now: i64,
        until: i64,
        units_done: i64,
    ) -> Result<i32, StoreError> {
        // The database's clock comes back with the row: the reading that
        // keeps this process's offset from it (`Clock`), with no round
        // trip of its own.
        let sent = now_micros();
        let (lock_key, database): (i32, i64) = sqlx::query_as(
            "INSERT INTO servers (id, started_at, heartbeat_at, expires_at, role, name, host, pid, threads, units_done) \
             VALUES ($1, $2, $2, $3, $4, $5, $6, $7, $8, $9) \
             ON CONFLICT (id) DO UPDATE SET heartbeat_at = $2, expires_at = $3, units_done = $9 \
             RETURNING lock_key, (extract(epoch FROM clock_timestamp()) * 1000000)::int8",
        )
        .bind(&*self.server_id)
        .bind(now)
        .bind(until)
        .bind(info.role)
        .bind(&info.name)
        .bind(&info.host)
        .bind(info.pid)
        .bind(info.threads)
        .bind(units_done)
        .fetch_one(&self.pool)
        .await?;
        self.clock.observe(sent, database, now_micros());
        Ok(lock_key)
    }

    pub(super) async fn beat_server(
        &self,
        now: i64,
        until: i64,
        units_done: i64,
    ) -> Result<(), StoreError> {
        let mut guard = self.registration.lock().await;
        let Some(registration) = guard.as_mut() else {
            return Ok(());
        };
        let Some(info) = self.info.lock().await.clone() else {
            return Ok(());
        };
        let lock_key = self.upsert_server(&info, now, until, units_done).await?;
        let alive = match registration.connection.as_mut() {
            Some(connection) if registration.lock_key == lock_key => {
                connection.ping().await.is_ok()
            }
            _ => false,
        };
        if !alive {
            registration.connection = None;
            registration.lock_key = lock_key;
            registration.connection = Some(self.take_lock(lock_key).await?);
            tracing::info!("took this server's lock on the database again");
        }
        Ok(())
    }

    pub async fn deregister_server(&self) -> Result<(), StoreError> {
        let registration = self.registration.lock().await.take();
        self.registered.store(false, Ordering::SeqCst);
        Q::delete_server(&self.pool, &self.server_id).await?;
        if let Some(connection) = registration.and_then(|r| r.connection) {
            let _ = connection.close().await;
        }
        Ok(())
    }

    /// A live process of the database that goes by `name`: its host and
    /// pid. A process that died holds no lock, so its row does not count
    /// even before it expires (a worker restarted under its name starts).
    pub async fn live_namesake(
        &self,
        name: &str,
        now: i64,
    ) -> Result<Option<(String, i64)>, StoreError> {
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT host, pid FROM servers WHERE name = $2 AND id <> $3 \
                 AND id NOT IN ({DEAD_SERVERS}) ORDER BY id LIMIT 1"
        )))
        .bind(now)
        .bind(name)
        .bind(&*self.server_id)
        .fetch_optional(&self.pool)
        .await?)
    }

    pub async fn live_servers(&self, now: i64) -> Result<Vec<String>, StoreError> {
        Ok(sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT id FROM servers WHERE id NOT IN ({DEAD_SERVERS}) ORDER BY id"
        )))
        .bind(now)
        .fetch_all(&self.pool)
        .await?)
    }
}
